"""One named case for every way mvstta.data.io refuses a file: the message names the file, the line where
there is one, and what was wrong."""

import re

import numpy as np
import pytest

from mvstta.data import MVSFormatError, read_cam, read_image, read_pair, read_pfm, read_pfm_shape

from .test_io import CAM_TEXT

CAM = CAM_TEXT.format(depth="425 2.5 192 905")


def _cam(old, new):
    assert old in CAM
    return CAM.replace(old, new, 1)


PFM = [
    (b"", "empty PFM file: expected the header 'Pf'/'PF', width height, and scale"),
    (b"PX\n2 2\n-1\n", "line 1: expected 'PF' or 'Pf' as the PFM header, got 'PX'"),
    (b"Pf\n2 2\n", "line 2: truncated PFM header: expected 'Pf'/'PF', width height, and scale"),
    (b"Pf\ntwo 2\n-1\n", "line 3: expected integer width and height and a float scale, got ['two', '2', '-1']"),
    (b"Pf\n0 2\n-1\n", "line 3: expected positive width/height and a nonzero scale, got ['0', '2', '-1']"),
    (b"Pf\n2 2\n0\n", "expected positive width/height and a nonzero scale"),
]
PFM_BODY = [  # what only read_pfm, which reads the body, refuses
    (b"Pf\n2 2\n-1\n" + b"\0" * 12, "truncated PFM data: 12 bytes, expected 16 for 2x2x1 float32"),
    (b"Pf\n2 2\n-1\n" + b"\0" * 16 + b"junk", "4 bytes after the 2x2 float32 data: not one PFM image"),
]

CAMS = [
    (b"\xff\xfe", "not a text file: byte 0xff at offset 0 is not UTF-8 text"),
    (_cam("extrinsic", "extrinsics"), "line 1: expected the word 'extrinsic', got 'extrinsics'"),
    (_cam("0 1 0 -0.25", "0 1 0"), "line 3: expected 4 numbers (extrinsic row 2 of 4), got 3"),
    (_cam("0 1 0 -0.25", "0 one 0 -0.25"), "line 3: expected numbers (extrinsic row 2 of 4), got '0 one 0 -0.25'"),
    (_cam("0 0 1 2\n0 0 0 1\n", "0 0 1 2\n"), "line 6: extrinsic has 3 rows, expected a 4x4 matrix"),
    (_cam("intrinsic", "intrinsics"), "line 7: expected the word 'intrinsic', got 'intrinsics'"),
    ("\n".join(CAM.splitlines()[:9]), "intrinsic has 2 rows, expected 3 rows of 3 numbers"),
    (CAM.replace("425 2.5 192 905", ""), "missing the depth line"),
    (_cam("425 2.5 192 905", "425"), "line 12: expected 'depth_min depth_interval [num_depth [depth_max]]', got '425'"),
    (_cam("425 2.5 192 905", "425 x"), "line 12: expected numbers on the depth line, got '425 x'"),
    (_cam("425 2.5 192 905", "425 2.5 192 inf"), "line 12: the depth line holds a non-finite number"),
    (_cam("0 0 0 1\n", "0 0 1 1\n"), "line 5: extrinsic's last row must be 0 0 0 1"),
    (_cam("1 0 0 0.5", "2 0 0 0.5"), "line 2: extrinsic's rotation has determinant 2"),
    (_cam("0 110 16\n0 0 1", "0 0 16\n0 0 1"), "line 8: intrinsic's focal lengths must be > 0, got fx 100 and fy 0"),
    (_cam("100 0 20", "-100 0 20"), "line 8: intrinsic's focal lengths must be > 0, got fx -100 and fy 110"),
    (_cam("0 110 16\n0 0 1", "0 110 16\n0 0.5 1"), "line 10: intrinsic's last row must be 0 0 1, got [0.0, 0.5, 1.0]"),
    (_cam("100 0 20\n0 110 16", "100 110 20\n100 110 16"), "line 8: intrinsic is singular"),
    (_cam("1 0 0 0.5\n0 1 0 -0.25", "1 0.5 0 0.5\n0 1 0 -0.25"),
     "line 2: extrinsic's rotation is not orthonormal: R R^T differs from the identity by 0.5"),
    (CAM + "0 0 1\n", "line 13: unexpected text after the depth line: '0 0 1'"),
    (_cam("0 0 1 2\n", "0 0 1 nan\n"), "line 4: extrinsic row 3 holds a non-finite number"),
    (_cam("425 2.5 192 905", "0 2.5"), "line 12: depth_min must be > 0, got 0.0"),
    (_cam("425 2.5 192 905", "425 0"), "line 12: depth_interval must be > 0, got 0.0"),
    (_cam("425 2.5 192 905", "425 2.5 1"), "line 12: num_depth must be an integer >= 2, got '1'"),
    (_cam("425 2.5 192 905", "425 2.5 192 400"), "line 12: depth_max 400.0 must exceed depth_min 425.0"),
]

PAIRS = [
    (b"", "empty pair file; expected the number of entries on the first line"),
    (b"two\n", "line 1: expected the number of entries, got 'two'"),
    (b"2\n0\n1 1 5.0\n", "line 1: declares 2 entries but holds 1"),
    (b"1\nzero\n1 1 5.0\n", "line 2: expected a reference view id, got 'zero'"),
    (b"1\n-3\n1 1 5.0\n", "line 2: reference view -3 does not exist (view ids are >= 0)"),
    (b"2\n0\n1 1 5.0\n0\n1 2 5.0\n", "line 4: reference view 0 is listed twice"),
    (b"1\n0\n1 one 5.0\n", "line 3: expected 'count id score id score ...', got '1 one 5.0'"),
    (b"1\n0\n2 1 5.0\n", "line 3: entry says 2 source views but lists 1"),
    (b"1\n0\n1 -1 5.0\n", "line 3: source view -1 of reference 0 does not exist"),
]


def _check(reader, tmp_path, name, data, message):
    path = tmp_path / name
    path.write_bytes(data if isinstance(data, bytes) else data.encode())
    with pytest.raises(MVSFormatError, match=re.escape(message)) as e:
        reader(path)
    assert str(e.value).startswith(str(path))


@pytest.mark.parametrize("data,message", PFM + PFM_BODY, ids=[m[:40] for _, m in PFM + PFM_BODY])
def test_pfm(tmp_path, data, message):
    _check(read_pfm, tmp_path, "d.pfm", data, message)


@pytest.mark.parametrize("data,message", PFM, ids=[m[:40] for _, m in PFM])
def test_pfm_shape_gives_the_readers_header_errors(tmp_path, data, message):
    _check(read_pfm_shape, tmp_path, "d.pfm", data, message)


@pytest.mark.parametrize("data,message", CAMS, ids=[m[:40] for _, m in CAMS])
def test_cam(tmp_path, data, message):
    _check(read_cam, tmp_path, "c_cam.txt", data, message)


@pytest.mark.parametrize("data,message", PAIRS, ids=[m[:40] for _, m in PAIRS])
def test_pair(tmp_path, data, message):
    _check(read_pair, tmp_path, "pair.txt", data, message)


def test_pair_with_a_bound(tmp_path):
    _check(lambda p: read_pair(p, num_views=2), tmp_path, "pair.txt", b"1\n0\n1 5 5.0\n",
           "line 3: source view 5 of reference 0 does not exist (views 0..1)")
    _check(lambda p: read_pair(p, num_views=2), tmp_path, "pair.txt", b"1\n4\n1 1 5.0\n",
           "line 2: reference view 4 does not exist (views 0..1)")


def test_images(tmp_path):
    _check(read_image, tmp_path, "x.png", b"not a png", "cannot decode image")
    _check(read_image, tmp_path, "zero.png", b"", "empty image file (0 bytes)")
    with pytest.raises(MVSFormatError) as e:
        read_image(tmp_path / "x.png")
    assert "\n" not in str(e.value) and "pip install" not in str(e.value)  # one line, none of imageio's advice
    from PIL import Image

    Image.fromarray(np.zeros((4, 4, 2), np.uint8), "LA").save(tmp_path / "la.png")  # converted, not refused
    assert read_image(tmp_path / "la.png").shape == (4, 4, 3)
    import imageio.v3 as iio

    iio.imwrite(tmp_path / "five.tif", np.zeros((4, 4, 5), np.uint8))
    _check(read_image, tmp_path, "five.tif", (tmp_path / "five.tif").read_bytes(),
           "expected an RGB image, got an array of shape (4, 4, 5)")
