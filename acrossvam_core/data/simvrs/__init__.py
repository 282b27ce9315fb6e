"""SimVRS: a simulated multi-embodiment robot-video benchmark written in the VRS clip format.

``generate(out, preset="small")`` renders clips of eight MuJoCo embodiments (seven robosuite arms
and ALOHA) doing instructed skills (move in a base-frame direction, open/close the gripper, reach a
named object, push an object), in ``standard`` and ``counterfactual`` protocols.
"""

from __future__ import annotations

from .embodiments import ROBOTS
from .generate import PRESETS, GenerateReport, generate

__all__ = ["PRESETS", "ROBOTS", "GenerateReport", "generate"]
