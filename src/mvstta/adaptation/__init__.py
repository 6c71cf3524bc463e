"""The adaptation core: what `TTAWrapper` and `MetaAuxTrainer` are built from, one idea per module.

* `plan`: the recipe a `TTAConfig` describes made concrete for one model (`resolve_plan` -> `Plan`);
  `structure` finds the coarsest stage's cost regulariser, `stages` the adapter that scores the chosen stages;
* `task`: one batch's validated inputs (`prepare`), at reduced resolution (`at_scale`), on a window of the
  images (`at_crop`), with fewer depth hypotheses (`at_depths`), with what the adapted parameters cannot change
  computed once (`with_shared_prefix`);
* `steps`: the one steps loop (`InnerLoop.run` -> `Steps`), with `update` (`StepRule`: the bounded step),
  `guard` (`judge`: which steps a `Guard` keeps) and `objective` (`photometric_objective`: the loss over all views);
* `parameters`: which parameters adapt and how they are substituted for a call; `modes`: the modules' modes
  while they adapt; `exclusive`: the model's lock and its checkpointed sections during a call;
* `shortcuts`: what the steps compute once, and where they stop, for code that offers no split;
* `call`: one adapting call (`adapt` -> `Adapted`: prediction, iterates, report), and `report`: the warnings a
  wrapper says about its calls;
* `vectorized`: meta-training's per-sample inner loops as one ``torch.func.vmap`` computation.
"""

from .call import Adapted, adapt, carried
from .modes import adaptation_mode, set_adaptation_mode
from .parameters import select_parameter_names
from .plan import Plan, resolve_plan
from .steps import InnerLoop, Steps, photometric_objective
from .structure import coarsest_regularizer
from .task import Task, at_crop, at_depths, at_scale, prepare, with_shared_prefix
from .update import StepRule

__all__ = ["Adapted", "InnerLoop", "Plan", "StepRule", "Steps", "Task", "adapt", "adaptation_mode",
           "at_crop", "at_depths", "at_scale", "carried", "coarsest_regularizer", "photometric_objective", "prepare",
           "resolve_plan", "select_parameter_names", "set_adaptation_mode", "with_shared_prefix"]
