"""Headless OpenGL for MuJoCo, whichever suite renders: EGL, else OSMesa, chosen before MuJoCo is imported."""

from __future__ import annotations

import os
import subprocess
import sys

BACKENDS = ("egl", "osmesa")
_CHECK = "import mujoco; c = mujoco.GLContext(8, 8); c.make_current(); c.free()"


_CHOSEN: str | None = None


def _try_backend(backend: str) -> str | None:
    """None when MuJoCo can make a GL context with `backend` (checked in a fresh process), else why not."""
    env = {**os.environ, "MUJOCO_GL": backend, "PYOPENGL_PLATFORM": backend}
    result = subprocess.run([sys.executable, "-c", _CHECK], env=env, capture_output=True, text=True, timeout=120)
    if result.returncode == 0:
        return None
    return (result.stderr.strip().splitlines() or ["no output"])[-1][:200]


def select_gl_backend() -> str:
    """Pick a headless OpenGL backend (EGL, then OSMesa) before MuJoCo is imported.

    A backend named in $MUJOCO_GL is checked and used. Raises RuntimeError saying what to install
    when it (or, without $MUJOCO_GL, each of EGL and OSMesa) fails.
    """
    global _CHOSEN
    if _CHOSEN is not None and os.environ.get("MUJOCO_GL") == _CHOSEN:
        return _CHOSEN
    requested = os.environ.get("MUJOCO_GL")
    if requested:
        if "mujoco" not in sys.modules:
            error = _try_backend(requested)
            if error:
                raise RuntimeError(f"MUJOCO_GL={requested} does not work here ({error}). Unset it to let open-liv "
                                   f"pick EGL or OSMesa, or on Debian/Ubuntu run `sudo bash scripts/setup_system.sh`")
        _CHOSEN = requested
        return requested
    if "mujoco" in sys.modules:
        raise RuntimeError("mujoco was imported before a headless OpenGL backend was chosen; set MUJOCO_GL=egl "
                           "(or osmesa) before importing mujoco or a simulator, or import open_liv.envs first")
    errors = []
    for backend in BACKENDS:
        error = _try_backend(backend)
        if error is None:
            os.environ["MUJOCO_GL"] = _CHOSEN = backend
            os.environ.setdefault("PYOPENGL_PLATFORM", backend)
            return backend
        errors.append(f"{backend}: {error}")
    raise RuntimeError("no headless OpenGL backend works for MuJoCo (" + "; ".join(errors) + "). On Debian/Ubuntu run "
                       "`sudo bash scripts/setup_system.sh` (installs libegl1 libgl1-mesa-dri libosmesa6), or set "
                       "MUJOCO_GL to a backend that works here")
