"""Record in the shipped checkpoints what issue 51's size rounds adopted (docs/records/size_anchor.md, the third;
docs/records/size_steps.md, the fourth): the image size they were trained at, and for the meta-trained one the step
bound's scaling and the steps' doubling in its stored settings.

    python benchmarks/ship_training_size.py [--check]

Both were trained on the ``train`` preset's 96x128 images (src/mvstta/checkpoints/README.md) before ``mvstta train``
recorded the size; this adds ``"training_size": [96, 128]`` to each (the weights, and so ``model_sha256``, are
unchanged), from which the cascade adapter's recipe takes ``max_step_rows = 192`` (`mvstta.adapters.training_size`),
and ``max_step_rows=192`` and ``steps_rows=384`` to ``casmvsnet-cpu-meta``'s stored ``tta`` (stored settings are
read whole, without the adapter's choice; the fourth round added the second). ``--check``: say whether the files
already hold them, write nothing (exit 1 where not).
"""

from __future__ import annotations

import argparse
import sys

from mvstta import TTAConfig
from mvstta.models import load_checkpoint, save_checkpoint, shipped_checkpoint

TRAINED = [96, 128]
ROWS, STEPS_ROWS = 2 * TRAINED[0], 4 * TRAINED[0]
SHIPPED = ("casmvsnet-cpu-baseline", "casmvsnet-cpu-meta")
#: what the file format itself writes (`save_checkpoint`): not carried over
WRITTEN = ("format", "backbone", "config", "model", "tta", "model_sha256")


def wanted(ckpt: dict) -> tuple[dict, dict | None]:
    """The entries ``ckpt`` should hold besides its weights, backbone and config (its other state with the training
    size), and its stored settings with the bound's scaling and the steps' doubling (``None``: it stores none)."""
    if ckpt.get("training_size") not in (None, TRAINED):
        raise ValueError(f"the checkpoint already records training_size {ckpt['training_size']}, not {TRAINED}")
    state = {k: v for k, v in ckpt.items() if k not in WRITTEN}
    tta = None if ckpt.get("tta") is None else {**ckpt["tta"], "max_step_rows": ROWS, "steps_rows": STEPS_ROWS}
    return {**state, "training_size": list(TRAINED)}, tta


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="write nothing; exit 1 where a file lacks them")
    args = ap.parse_args()
    missing = 0
    for name in SHIPPED:
        path = shipped_checkpoint(name)
        model, ckpt = load_checkpoint(path)
        state, tta = wanted(ckpt)
        stored = None if ckpt.get("tta") is None else TTAConfig.from_dict(ckpt["tta"])
        if all(ckpt.get(k) == v for k, v in state.items()) and stored == (tta and TTAConfig.from_dict(tta)):
            print(f"{name}: records training_size {TRAINED}"
                  + (f", tta max_step_rows {ROWS}, steps_rows {STEPS_ROWS}" if tta else ""))
            continue
        missing += 1
        if args.check:
            print(f"{name}: does not record them yet")
            continue
        save_checkpoint(path, model, ckpt["backbone"], ckpt["config"],
                        tta=None if tta is None else TTAConfig.from_dict(tta), **state)
        print(f"{name}: wrote {path}")
    return 1 if args.check and missing else 0


if __name__ == "__main__":
    sys.exit(main())
