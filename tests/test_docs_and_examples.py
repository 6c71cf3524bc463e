"""The documentation's code runs as written, and so do the examples."""

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def _blocks(path):
    return re.findall(r"```python\n(.*?)```", path.read_text(), flags=re.S)


EXCERPT = "# excerpt of "


@pytest.mark.parametrize("path", [p for p in DOCS if _blocks(p)], ids=lambda p: p.name)
def test_doc_code_blocks_run(path):
    for code in _blocks(path):
        if code.startswith(EXCERPT):  # an excerpt must appear verbatim in the file it names (which runs below)
            source = ROOT / code[len(EXCERPT):].split()[0]
            assert code.split("\n", 1)[1] in source.read_text(), f"{path.name}: excerpt differs from {source}"
            continue
        exec(compile(code, str(path), "exec"), {"__name__": "__doc_example__"})


@pytest.mark.parametrize("args", [["custom_adapter.py"], ["casmvsnet_tta.py", "--iters", "3", "--steps", "1"]],
                         ids=lambda a: a[0])
def test_examples_run(args):
    res = subprocess.run([sys.executable, str(ROOT / "examples" / args[0]), *args[1:]], capture_output=True,
                         text=True, timeout=600)
    assert res.returncode == 0, res.stderr
    if args[0] == "casmvsnet_tta.py":
        rows = [line.split() for line in res.stdout.splitlines() if line.startswith(("baseline", "MVS-TTA"))]
        assert [r[0] for r in rows] == ["baseline", "MVS-TTA"] and all(len(r) == 4 for r in rows)
    else:
        assert res.stdout.split()[-1] == "2"  # steps taken


def test_api_page_has_a_two_line_wrap():
    text = (ROOT / "docs" / "api.md").read_text()
    assert "# line 1" in text and "# line 2" in text


def test_wrap_toy_model_example_runs():
    res = subprocess.run([sys.executable, str(ROOT / "examples" / "wrap_toy_model.py"), "--iters", "10",
                          "--test-scenes", "1"], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    lines = res.stdout.splitlines()
    assert any(line.startswith("baseline") for line in lines) and any(line.startswith("MVS-TTA") for line in lines)
    values = [float(x) for line in lines if line.startswith(("baseline", "MVS-TTA")) for x in line.split()[1:]]
    assert len(values) == 6 and all(v == v for v in values)
