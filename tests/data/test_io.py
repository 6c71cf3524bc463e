"""Readers and writers of the MVSNet file formats (mvstta.data.io, mvstta.data.pairs)."""

import numpy as np
import pytest

from mvstta.data import (
    Camera,
    MVSFormatError,
    read_cam,
    read_image,
    read_pair,
    read_pfm,
    read_pfm_shape,
    write_cam,
    write_image,
    write_pair,
    write_pfm,
)

CAM_TEXT = """extrinsic
1 0 0 0.5
0 1 0 -0.25
0 0 1 2
0 0 0 1

intrinsic
100 0 20
0 110 16
0 0 1

{depth}
"""


def _write(path, text):
    path.write_text(text)
    return path


# ----------------------------------------------------------------------------------------------- PFM
def test_pfm_round_trip_grey_is_exact_and_bottom_up(tmp_path):
    arr = np.arange(12, dtype=np.float32).reshape(3, 4) * 0.5 - 1.25
    path = tmp_path / "d.pfm"
    write_pfm(path, arr)
    back = read_pfm(path)
    assert back.dtype == np.float32 and back.shape == (3, 4)
    np.testing.assert_array_equal(back, arr)
    raw = path.read_bytes()
    assert raw.startswith(b"Pf\n4 3\n-1\n")
    body = np.frombuffer(raw[len(b"Pf\n4 3\n-1\n"):], dtype="<f4").reshape(3, 4)
    np.testing.assert_array_equal(body[0], arr[2])  # first stored row is the bottom one


def test_pfm_round_trip_colour(tmp_path):
    arr = np.random.default_rng(0).normal(size=(5, 6, 3)).astype(np.float32)
    path = tmp_path / "c.pfm"
    write_pfm(path, arr)
    assert path.read_bytes().startswith(b"PF\n6 5\n")
    np.testing.assert_array_equal(read_pfm(path), arr)


def test_pfm_big_endian_positive_scale(tmp_path):
    arr = np.array([[1.5, -2.0, 3.25], [4.0, 5.5, 1e6]], dtype=np.float32)
    path = tmp_path / "be.pfm"
    path.write_bytes(b"Pf\n3 2\n1.0\n" + np.flipud(arr).astype(">f4").tobytes())
    np.testing.assert_array_equal(read_pfm(path), arr)


@pytest.mark.parametrize("arr, header", [
    (np.zeros((3, 4), np.float32), b"Pf\n4 3\n-1\n"),
    (np.zeros((5, 6, 3), np.float32), b"PF\n6 5\n-1\n"),
    (np.zeros((2, 7), np.float32), b"Pf\n# a comment line\n7\n2 -1.0\n"),  # comments, tokens over lines
])
def test_pfm_shape_is_the_readers_shape_from_the_header_alone(tmp_path, arr, header):
    path = tmp_path / "d.pfm"
    path.write_bytes(header + np.flipud(arr).astype("<f4").tobytes())
    assert read_pfm_shape(path) == read_pfm(path).shape == arr.shape
    path.write_bytes(header + b"\0" * 8)  # the body is not read: a truncated one is the reader's error only
    assert read_pfm_shape(path) == arr.shape
    with pytest.raises(MVSFormatError, match="truncated PFM data"):
        read_pfm(path)


def test_pfm_truncated_data_names_the_file(tmp_path):
    path = tmp_path / "short.pfm"
    path.write_bytes(b"Pf\n4 3\n-1\n" + np.zeros(5, dtype="<f4").tobytes())
    with pytest.raises(MVSFormatError, match="truncated PFM data") as e:
        read_pfm(path)
    assert str(path) in str(e.value) and e.value.path == path


def test_pfm_truncated_header_and_bad_magic(tmp_path):
    path = _write(tmp_path / "h.pfm", "Pf\n4 3\n")
    with pytest.raises(MVSFormatError, match="truncated PFM header") as e:
        read_pfm(path)
    assert str(path) in str(e.value)
    bad = _write(tmp_path / "bad.pfm", "P6\n4 3\n255\n")
    with pytest.raises(MVSFormatError, match=r"line 1: expected 'PF' or 'Pf'"):
        read_pfm(bad)


def test_pfm_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.pfm"):
        read_pfm(tmp_path / "nope.pfm")


def test_write_pfm_rejects_bad_shape(tmp_path):
    with pytest.raises(ValueError, match=r"\(2, 2, 2\)"):
        write_pfm(tmp_path / "x.pfm", np.zeros((2, 2, 2)))


# ----------------------------------------------------------------------------------------------- cams
def test_read_cam_values(tmp_path):
    cam = read_cam(_write(tmp_path / "c.txt", CAM_TEXT.format(depth="425 2.5 192 905")))
    np.testing.assert_array_equal(cam.extrinsic[:3, 3], [0.5, -0.25, 2.0])
    np.testing.assert_array_equal(cam.intrinsic, [[100, 0, 20], [0, 110, 16], [0, 0, 1]])
    assert (cam.depth_min, cam.depth_interval, cam.num_depth, cam.depth_max) == (425.0, 2.5, 192, 905.0)
    short = read_cam(_write(tmp_path / "s.txt", CAM_TEXT.format(depth="2.0 0.01")))
    assert (short.depth_min, short.depth_interval, short.num_depth, short.depth_max) == (2.0, 0.01, None, None)


def test_cam_with_3x3_extrinsic_names_the_line(tmp_path):
    text = "extrinsic\n1 0 0\n0 1 0\n0 0 1\n\nintrinsic\n100 0 20\n0 110 16\n0 0 1\n\n425 2.5\n"
    path = _write(tmp_path / "bad_cam.txt", text)
    with pytest.raises(MVSFormatError, match=r"line 2: expected 4 numbers \(extrinsic row 1 of 4\), got 3") as e:
        read_cam(path)
    assert e.value.line == 2 and str(path) in str(e.value)


@pytest.mark.parametrize("dmin", ["0", "-3.5"])
def test_cam_non_positive_depth_min(tmp_path, dmin):
    path = _write(tmp_path / "c.txt", CAM_TEXT.format(depth=f"{dmin} 2.5"))
    with pytest.raises(MVSFormatError, match=r"line 12: depth_min must be > 0") as e:
        read_cam(path)
    assert str(path) in str(e.value)


def test_cam_round_trip(tmp_path):
    rng = np.random.default_rng(1)
    E = np.eye(4)
    E[:3, :3] = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    E[:3, 3] = rng.normal(size=3)
    K = np.array([[361.54, 0.0, 82.9], [0.0, 360.4, 66.3], [0.0, 0.0, 1.0]])
    for nd, dmax in ((None, None), (128, None), (192, 935.5)):
        cam = Camera(E, K, 425.0, 2.65, nd, dmax)
        write_cam(tmp_path / "c.txt", cam)
        back = read_cam(tmp_path / "c.txt")
        np.testing.assert_allclose(back.extrinsic, E, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(back.intrinsic, K, rtol=1e-9)
        assert (back.depth_min, back.depth_interval, back.num_depth, back.depth_max) == (425.0, 2.65, nd, dmax)


def test_cam_missing_intrinsic_word(tmp_path):
    path = _write(tmp_path / "c.txt", CAM_TEXT.format(depth="1 1").replace("intrinsic", "intrinsics"))
    with pytest.raises(MVSFormatError, match="line 7: expected the word 'intrinsic'"):
        read_cam(path)


# ----------------------------------------------------------------------------------------------- pairs
def test_pair_round_trip_keeps_file_order(tmp_path):
    pairs = {0: [(2, 10.5), (1, 3.0)], 1: [(0, 7.25), (2, 1.0)], 2: [(1, 2.0), (0, 0.5)]}
    write_pair(tmp_path / "pair.txt", pairs)
    assert (tmp_path / "pair.txt").read_text().splitlines()[:3] == ["3", "0", "2 2 10.5 1 3"]
    assert read_pair(tmp_path / "pair.txt") == pairs


def test_pair_drops_the_reference_as_its_own_source_and_repeated_sources_naming_the_line(tmp_path):
    # the public converters list the reference itself last, with score 0, in scenes of up to 10 views
    path = _write(tmp_path / "pair.txt", "2\n0\n3 1 5.0 2 4.0 0 0.0\n1\n3 0 5.0 2 3.0 0 1.0\n")
    with pytest.warns(UserWarning, match=r"line 3: reference view 0 lists itself among its source views; dropped "
                                         r"\(1 of 3\), so it has 2"):
        pairs = read_pair(path)
    assert pairs == {0: [(1, 5.0), (2, 4.0)], 1: [(0, 5.0), (2, 3.0)]}  # repeats keep their first place


def test_pair_unknown_view_names_the_line(tmp_path):
    path = _write(tmp_path / "pair.txt", "2\n0\n1 1 5.0\n1\n1 7 5.0\n")
    assert read_pair(path)[1] == [(7, 5.0)]  # without a bound, ids only need to be >= 0 (readers bound them)
    with pytest.raises(MVSFormatError, match=r"line 5: source view 7 of reference 1 does not exist") as e:
        read_pair(path, num_views=3)
    assert str(path) in str(e.value)
    with pytest.raises(MVSFormatError, match=r"line 3: source view 1 of reference 0 does not exist"):
        read_pair(path, num_views=1)


def test_pair_first_line_counts_entries_not_images(tmp_path):
    """MVSNet practice: a pair file may list only some reference views of a scene with more images."""
    path = _write(tmp_path / "pair.txt", "1\n5\n2 9 3.0 2 1.0\n")
    assert read_pair(path, num_views=10) == {5: [(9, 3.0), (2, 1.0)]}
    for text, what in (("2\n5\n2 9 3.0 2 1.0\n", "declares 2 entries but holds 1"),
                       ("1\n5\n1 9 3.0\n6\n1 9 3.0\n", "declares 1 entries but holds 2"),
                       ("2\n5\n1 9 3.0\n5\n1 8 3.0\n", "line 4: reference view 5 is listed twice"),
                       ("1\n-1\n1 9 3.0\n", "line 2: reference view -1 does not exist")):
        with pytest.raises(MVSFormatError, match=what):
            read_pair(_write(tmp_path / "bad.txt", text))


def test_pair_count_mismatch(tmp_path):
    path = _write(tmp_path / "pair.txt", "1\n0\n2 1 5.0\n")
    with pytest.raises(MVSFormatError, match="line 3: entry says 2 source views but lists 1"):
        read_pair(path)


# ----------------------------------------------------------------------------------------------- images
def test_image_round_trip_png_and_grey(tmp_path):
    import imageio.v3 as iio

    arr = np.random.default_rng(2).integers(0, 256, size=(4, 5, 3)) / 255.0
    write_image(tmp_path / "a.png", arr)
    back = read_image(tmp_path / "a.png")
    assert back.dtype == np.float32 and back.shape == (4, 5, 3)
    np.testing.assert_allclose(back, arr, atol=1e-6)
    iio.imwrite(tmp_path / "g.png", np.array([[0, 255], [51, 102]], dtype=np.uint8))
    grey = read_image(tmp_path / "g.png")
    np.testing.assert_allclose(grey[..., 1], [[0, 1], [0.2, 0.4]], atol=1e-6)
    np.testing.assert_array_equal(grey[..., 0], grey[..., 2])


@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # imageio tries its legacy plugins on junk
def test_image_missing_and_undecodable(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing image"):
        read_image(tmp_path / "none.png")
    _write(tmp_path / "junk.png", "not an image")
    with pytest.raises(MVSFormatError, match="cannot decode image"):
        read_image(tmp_path / "junk.png")


@pytest.mark.parametrize("old,new,what", [
    ("0 1 0 -0.25", "0 nan 0 -0.25", r"line 3: extrinsic row 2 holds a non-finite number"),
    ("0 0 1 2\n", "0 0 1 inf\n", r"line 4: extrinsic row 3 holds a non-finite number"),
    ("100 0 20", "inf 0 20", r"line 8: intrinsic row 1 holds a non-finite number"),
    ("0 110 16", "0 nan 16", r"line 9: intrinsic row 2 holds a non-finite number"),
    ("1 0 0 0.5\n0 1 0 -0.25", "0 0 0 0.5\n0 1 0 -0.25", r"line 2: extrinsic's rotation has determinant 0"),
    ("1 0 0 0.5\n0 1 0 -0.25", "-1 0 0 0.5\n0 1 0 -0.25", r"rotation has determinant -1"),
])
def test_cam_rejects_non_finite_and_singular_cameras_naming_the_line(tmp_path, old, new, what):
    """Accepted before, these gave rel = 100 or a wrong value with exit status 0."""
    text = CAM_TEXT.format(depth="425 2.5 192 905")
    assert old in text
    path = _write(tmp_path / "c.txt", text.replace(old, new))
    with pytest.raises(MVSFormatError, match=what) as e:
        read_cam(path)
    assert str(path) in str(e.value)


@pytest.mark.parametrize("depth,what", [
    ("425 2.5 nan", "non-finite"), ("425 2.5 0", "num_depth must be an integer >= 2, got '0'"),
    ("425 2.5 -192", "num_depth must be an integer >= 2"), ("425 2.5 19.5", "num_depth must be an integer >= 2"),
    ("425 2.5 192 nan", "non-finite"), ("425 2.5 192 inf", "non-finite"), ("425 inf", "non-finite"),
])
def test_cam_rejects_bad_depth_lines(tmp_path, depth, what):
    path = _write(tmp_path / "c.txt", CAM_TEXT.format(depth=depth))
    with pytest.raises(MVSFormatError, match=f"line 12: .*{what}"):
        read_cam(path)


def _pil(tmp_path, name, rgb, mode):
    from PIL import Image

    Image.fromarray(rgb).convert(mode).save(tmp_path / name)
    return tmp_path / name


@pytest.mark.parametrize("mode,name", [("1", "bw.png"), ("P", "pal.png"), ("LA", "la.png"), ("CMYK", "cmyk.jpg"),
                                       ("L", "grey.png")])
def test_images_in_other_modes_come_out_as_rgb_in_the_same_colours(tmp_path, mode, name):
    """1-bit PNG came out near-black and CMYK JPEG in wrong colours; compare with PIL's own RGB conversion."""
    from PIL import Image

    rgb = (np.random.default_rng(0).random((8, 10, 3)) * 255).astype(np.uint8)
    path = _pil(tmp_path, name, rgb, mode)
    with Image.open(path) as im:
        expected = np.asarray(im.convert("RGB")).astype(np.float32) / 255.0
    got = read_image(path)
    assert got.shape == (8, 10, 3) and got.dtype == np.float32
    np.testing.assert_allclose(got, expected, atol=1e-6)
    if mode == "1":
        assert set(np.unique(got)) <= {0.0, 1.0} and got.max() == 1.0


def test_float_images_are_read_in_range_or_refused(tmp_path):
    from PIL import Image

    grey = np.linspace(0, 1, 80, dtype=np.float32).reshape(8, 10)
    Image.fromarray(grey).save(tmp_path / "f.tif")
    np.testing.assert_allclose(read_image(tmp_path / "f.tif")[..., 1], grey, atol=1e-7)
    Image.fromarray(grey * 255).save(tmp_path / "g.tif")
    with pytest.raises(MVSFormatError, match=r"g\.tif.*float image must hold values in \[0, 1\], got \[0, 255\]"):
        read_image(tmp_path / "g.tif")
    Image.fromarray((grey * 1e6).astype(np.int32)).save(tmp_path / "i.tif")
    with pytest.raises(MVSFormatError, match=r"i\.tif.*int32 images .* have no known scale"):
        read_image(tmp_path / "i.tif")
