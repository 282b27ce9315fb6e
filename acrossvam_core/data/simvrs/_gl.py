"""The one place SimVRS picks MuJoCo's offscreen GL backend: ``MUJOCO_GL=egl`` unless already set.

MuJoCo reads ``MUJOCO_GL`` once, when ``mujoco`` is first imported, to choose its rendering
context; set later it has no effect. The package ``__init__`` imports this module before any
submodule, and Python runs a package's ``__init__`` before its submodules, so every simvrs module
that imports mujoco sees it, in spawned workers too (they inherit the environment and import the
package again to unpickle their task).
"""

from __future__ import annotations

import os


def use_default_gl() -> None:
    """Default ``MUJOCO_GL`` to ``egl``, keeping a caller's choice (``osmesa``, ``glfw``)."""
    os.environ.setdefault("MUJOCO_GL", "egl")


use_default_gl()
