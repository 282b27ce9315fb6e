"""SimVRS: a simulated multi-embodiment robot-video benchmark written as AcrossVAM clip folders.

``generate(out, preset="small")`` renders clips of eight MuJoCo embodiments (seven robosuite arms
and ALOHA) doing instructed skills (move in a base-frame direction, open/close the gripper, reach a
named object, push an object), in ``standard`` and ``counterfactual`` protocols.

Modules: :mod:`.presets` (what to generate), :mod:`.plan` (the clip plan), :mod:`.skills` (what a
clip shows), :mod:`.simulate` (one unit to clip records), :mod:`.generate` (the job), on top of
:mod:`.embodiments`, :mod:`.scene`, :mod:`.controllers` and :mod:`.instructions`.
"""

from __future__ import annotations

from . import _gl  # noqa: F401  first: sets MUJOCO_GL before any submodule imports mujoco
from .embodiments import ROBOTS
from .generate import GenerateReport, generate
from .presets import PRESETS

__all__ = ["PRESETS", "ROBOTS", "GenerateReport", "generate"]
