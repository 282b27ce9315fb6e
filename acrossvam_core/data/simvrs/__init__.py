"""SimVRS: a simulated multi-embodiment robot-video benchmark written as AcrossVAM clip folders.

``generate(out, preset="small")`` renders clips of eight MuJoCo embodiments (seven robosuite arms
and ALOHA) doing instructed skills (move in a base-frame direction, open/close the gripper, reach a
named object, push an object; version 2 adds speed/distance words, distractors, reach-then-lift
and held-out phrasings), in ``standard``, ``counterfactual`` and (version 2) ``redirect`` protocols.

Modules: :mod:`.presets` (what to generate, and the generator version), :mod:`.plan` (the clip
plan), :mod:`.skills` / :mod:`.skills_v2` (what a clip shows), :mod:`.simulate` (one unit to clip
records), :mod:`.generate` (the job), on top of
:mod:`.embodiments`, :mod:`.scene`, :mod:`.controllers` and :mod:`.instructions`.
"""

from __future__ import annotations

from . import _gl  # noqa: F401  first: sets MUJOCO_GL before any submodule imports mujoco
from .embodiments import ROBOTS
from .generate import GenerateReport, generate
from .presets import PRESETS

__all__ = ["PRESETS", "ROBOTS", "GenerateReport", "generate"]
