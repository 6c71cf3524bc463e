"""The three text parsers on arbitrary bytes: a result or MVSFormatError, never another exception or a hang
(and the PFM header reader in agreement with the PFM reader)."""

import tempfile
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mvstta.data import MVSFormatError, read_cam, read_pair, read_pfm, read_pfm_shape

from .test_io import CAM_TEXT

_DIR = Path(tempfile.mkdtemp(prefix="mvstta_fuzz_"))

#: bytes near the real formats (so that the fuzzer reaches past the first line), plus arbitrary ones
_NEAR = {
    "pfm": [b"Pf\n4 3\n-1\n", b"PF\n2 2\n1.0\n", b"Pf\n"],
    "cam": [CAM_TEXT.format(depth="425 2.5 192 905").encode(), b"extrinsic\n1 0 0 0\n"],
    "pair": [b"2\n0\n1 1 5.0\n1\n1 0 5.0\n", b"1\n0\n"],
}


def _cases(kind):
    near = st.sampled_from(_NEAR[kind])
    mutated = st.tuples(near, st.integers(0, 400), st.binary(max_size=40)).map(
        lambda t: t[0][: t[1]] + t[2] + t[0][t[1]:])
    return st.one_of(st.binary(max_size=200), mutated, near.map(lambda b: b[: len(b) // 2]))


def _parse(kind, data):
    path = _DIR / f"case.{kind}"
    path.write_bytes(data)
    reader = {"pfm": read_pfm, "cam": read_cam, "pair": read_pair}[kind]
    try:
        reader(path)
    except MVSFormatError as e:
        assert str(path) in str(e)


@pytest.mark.parametrize("kind", ["pfm", "cam", "pair"])
def test_parsers_never_raise_anything_but_mvs_format_error(kind):
    @settings(max_examples=300, deadline=2000, suppress_health_check=[HealthCheck.too_slow])
    @given(_cases(kind))
    def run(data):
        _parse(kind, data)

    run()


def test_pfm_shape_agrees_with_the_reader_on_arbitrary_bytes():
    """Where read_pfm reads a file, read_pfm_shape gives its shape; where read_pfm_shape refuses one, read_pfm
    refuses it with the same message; read_pfm alone refuses a truncated body."""
    path = _DIR / "case_shape.pfm"

    @settings(max_examples=300, deadline=2000, suppress_health_check=[HealthCheck.too_slow])
    @given(_cases("pfm"))
    def run(data):
        path.write_bytes(data)
        try:
            shape = read_pfm_shape(path)
        except MVSFormatError as e:
            with pytest.raises(MVSFormatError) as full:
                read_pfm(path)
            assert str(full.value) == str(e)
            return
        try:
            assert read_pfm(path).shape == shape
        except MVSFormatError as e:
            assert "truncated PFM data" in str(e)

    run()
