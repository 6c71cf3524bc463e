site_name: mvstta
site_description: Test-time adaptation for learning-based multi-view stereo (MVS-TTA)
docs_dir: docs
site_dir: build/site
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
markdown_extensions:
  - tables
  - admonition
  - toc:
      permalink: true
  - pymdownx.superfences
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [src]
          options:
            show_source: false
            docstring_style: google
            docstring_options:
              warn_missing_types: false
            members_order: source
            show_root_heading: true
            heading_level: 2
validation:
  links:
    not_found: warn
    anchors: info
    unrecognized_links: info
nav:
  - Home: index.md
  - User guide:
      - Quick start: quickstart.md
      - Which settings: settings.md
      - API: api.md
      - API reference: reference.md
      - Adapters: adapters.md
      - Public models: public_models.md
      - Data: data.md
      - Procedural scenes: synthetic.md
      - Point clouds: fusion.md
      - Your own scene: photos.md
      - Many processes: distributed.md
      - Reliability: reliability.md
      - What we write ourselves: dependencies.md
  - Records:
      - records/index.md
