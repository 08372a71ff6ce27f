"""`impact reproduce`: the paper's experiment end to end (docs/reproduce.md).

Demonstrations per task and condition with the scripted operator, one policy per dataset,
policy rollouts and the scripted operator under the same controllers, the k_st check on
held-out episodes, and the report beside the paper's table; every stage resumable.
"""

from impact_hal.reproduce.presets import CONDITIONS, Preset, load_preset, preset_names

__all__ = ["CONDITIONS", "Preset", "load_preset", "preset_names"]
