"""Checkpoint files: integrity hash, and one clear message for each way a file can be wrong."""

import pickle

import pytest
import torch

from mvstta._checkpoint import FORMAT, read_checkpoint, weights_hash, write_checkpoint
from mvstta.models import TinyMVSNet, load_checkpoint, save_checkpoint, shipped_checkpoint


def test_a_flipped_byte_in_the_weights_is_refused(tmp_path):
    model = TinyMVSNet()
    with torch.no_grad():
        next(model.parameters()).fill_(0.123456789)  # a pattern to find in the file
    path = save_checkpoint(tmp_path / "m.pt", model, "tiny", {})
    raw = bytearray(path.read_bytes())
    pattern = torch.tensor([0.123456789], dtype=torch.float32).numpy().tobytes()
    at = raw.find(pattern * 4)
    assert at > 0
    raw[at + 1] ^= 0x01
    bad = tmp_path / "bad.pt"
    bad.write_bytes(bytes(raw))
    assert torch.load(bad, weights_only=True)["model"]  # torch itself reads it without a word
    with pytest.raises(ValueError, match="corrupted: its weights do not match the hash"):
        load_checkpoint(bad)
    load_checkpoint(path)  # the intact file loads


def test_the_hash_covers_names_shapes_dtypes_and_values():
    sd = {"a": torch.arange(6.0).view(2, 3), "b": torch.tensor(3)}
    h = weights_hash(sd)
    assert weights_hash({"a": sd["a"].clone(), "b": torch.tensor(3)}) == h
    for other in ({"a": sd["a"].view(3, 2), "b": sd["b"]}, {"a": sd["a"].double(), "b": sd["b"]},
                  {"c": sd["a"], "b": sd["b"]}, {"a": sd["a"] + 1e-6, "b": sd["b"]},
                  {"aa": sd["a"], "b": sd["b"]}):  # a new name in the same sort order: the names count too
        assert weights_hash(other) != h


def test_shipped_checkpoints_carry_their_hash():
    for name in ("casmvsnet-cpu-baseline", "casmvsnet-cpu-meta"):
        ck = read_checkpoint(shipped_checkpoint(name))
        assert ck["model_sha256"] == weights_hash(ck["model"])


class _Boom:
    def __reduce__(self):
        return (exec, ("raise SystemExit('executed')",))


@pytest.mark.parametrize("make,message", [
    (lambda p: p.write_bytes(b""), "the file is empty"),
    (lambda p: p.write_bytes(b"not a zip at all"), "is not a readable checkpoint"),
    (lambda p: torch.save({"format": FORMAT, "step": 3}, p), r"without its weights \(no 'model' entry"),
    (lambda p: p.write_bytes(pickle.dumps({"x": _Boom()})), "is not a readable checkpoint"),
    (lambda p: torch.save({"format": FORMAT, "model": {}, "x": _Boom()}, p), "never unpickled"),
])
def test_bad_files_get_a_message_that_says_what_is_wrong(tmp_path, make, message):
    path = tmp_path / "c.pt"
    make(path)
    with pytest.raises(ValueError, match=message) as e:
        read_checkpoint(path)
    assert str(path) in str(e.value) and "weights_only=False" not in str(e.value)


def test_a_missing_checkpoint_lists_the_shipped_names(tmp_path):
    for name in ("nope", "casmvsnet-cpu-metaa.pt", str(tmp_path / "missing.pt")):
        with pytest.raises(FileNotFoundError, match="shipped: casmvsnet-cpu-baseline, casmvsnet-cpu-meta"):
            load_checkpoint(name)
    model, _ = load_checkpoint("casmvsnet-cpu-meta.pt")  # the shipped name with its file suffix
    assert sum(p.numel() for p in model.parameters()) > 0


def test_write_checkpoint_needs_the_weights(tmp_path):
    with pytest.raises(ValueError, match="needs 'model'"):
        write_checkpoint(tmp_path / "x.pt", {"step": 1})


def test_a_recorded_training_size_is_put_on_the_model_and_checked(tmp_path):
    save_checkpoint(tmp_path / "none.pt", TinyMVSNet(), "tiny", {})
    assert not hasattr(load_checkpoint(tmp_path / "none.pt")[0], "training_size")  # none recorded: none declared
    save_checkpoint(tmp_path / "a.pt", TinyMVSNet(), "tiny", {}, training_size=[32, 40])
    assert load_checkpoint(tmp_path / "a.pt")[0].training_size == (32, 40)
    save_checkpoint(tmp_path / "b.pt", TinyMVSNet(), "tiny", {}, training_size=[32, 0])
    with pytest.raises(ValueError, match=r"b\.pt: the checkpoint's training_size: TinyMVSNet\.training_size must be"):
        load_checkpoint(tmp_path / "b.pt")
    for name in ("casmvsnet-cpu-baseline", "casmvsnet-cpu-meta"):  # trained at 96x128, recorded since 2026-12-24
        assert read_checkpoint(shipped_checkpoint(name))["training_size"] == [96, 128]
