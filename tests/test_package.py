"""`pip install .` gives a working package that needs no file from this checkout."""

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_pyproject_admits_the_pinned_cpu_torch():
    tomllib = pytest.importorskip("tomllib")  # Python >= 3.11; the wheel test below runs on 3.10 too
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    torch_req = next(d for d in meta["dependencies"] if d.startswith("torch"))
    from packaging.specifiers import SpecifierSet

    assert "2.13.0" in SpecifierSet(torch_req[len("torch"):])
    assert meta["requires-python"] == ">=3.10"
    assert {"pytest", "hypothesis", "higher", "ruff"} <= {
        d.split(">")[0].split("=")[0] for d in meta["optional-dependencies"]["dev"]}


def test_wheel_installs_and_imports_outside_the_checkout(tmp_path):
    wheel_dir, site = tmp_path / "wheels", tmp_path / "site"
    build = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(wheel_dir), str(ROOT)],
                           capture_output=True, text=True, timeout=600)
    assert build.returncode == 0, build.stderr
    (wheel,) = wheel_dir.glob("mvstta-*.whl")
    inst = subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(site),
                           str(wheel)], capture_output=True, text=True, timeout=600)
    assert inst.returncode == 0, inst.stderr
    code = (
        "import mvstta, torch\n"
        "torch.manual_seed(0)\n"
        "from mvstta.models import TinyMVSNet\n"
        "from mvstta.data.synthetic import textured_plane_scene\n"
        "b = textured_plane_scene(views=3)\n"
        "out = mvstta.TTAWrapper(TinyMVSNet().eval(), mvstta.PhotometricConsistencyLoss(), steps=1, lr=1.0)("
        "b['imgs'], b['proj_matrices'], b['depth_values'])\n"
        "print(mvstta.__file__, out['tta']['steps'] + out['tta']['skipped'])\n"
    )
    run = subprocess.run([sys.executable, "-I", "-c", f"import sys; sys.path.insert(0, {str(site)!r})\n" + code],
                         capture_output=True, text=True, cwd=tmp_path, timeout=300)
    assert run.returncode == 0, run.stderr
    path, steps = run.stdout.split()
    assert path.startswith(str(site)) and steps == "1"  # one step taken or, by the guard, skipped


def test_importing_the_library_and_its_command_line_loads_no_plotting_fusion_or_colmap_library():
    import subprocess
    import sys

    code = ("import sys, mvstta, mvstta.cli; mvstta.cli.build_parser(); "
            "print(sorted(m for m in ('matplotlib', 'scipy', 'plyfile', 'pycolmap') if m in sys.modules))")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "[]"
