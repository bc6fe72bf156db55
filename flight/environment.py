"""What a command needs of the process it runs in, checked before it starts: a working
directory that still exists (one deleted under the shell made multiprocessing's spawn
fail with a bare "[Errno 2] No such file or directory", after the run folder was made),
and a MUJOCO_GL that MuJoCo accepts (a wrong one raised RuntimeError from `import
mujoco`: a traceback, or an experiment's twin runs each failing after their retries)."""

from __future__ import annotations

import os
import platform

from flight.config import ConfigError

# MuJoCo's accepted values (mujoco/rendering/classic/gl_context.py, read lower-cased and
# stripped as it does): the disabling words, the portable ones, then each system's own.
MUJOCO_GL_ANY = ("disable", "disabled", "off", "false", "0",
                 "enable", "enabled", "on", "true", "1", "glfw", "")
MUJOCO_GL_SYSTEM = {"Linux": ("glx", "egl", "osmesa"), "Windows": ("wgl",),
                    "Darwin": ("cgl",)}


def check_working_directory() -> None:
    """ConfigError unless the working directory exists (every relative path, and each
    child process's start, needs it)."""
    try:
        os.getcwd()
    except FileNotFoundError:
        raise ConfigError("the working directory no longer exists (deleted after the "
                          "shell entered it): cd to an existing folder") from None


def check_mujoco_gl() -> None:
    """ConfigError unless MUJOCO_GL is unset or a value MuJoCo accepts here."""
    given = os.environ.get("MUJOCO_GL")
    if given is None:
        return
    allowed = (*MUJOCO_GL_ANY, *MUJOCO_GL_SYSTEM.get(platform.system(), ()))
    if given.lower().strip() not in allowed:
        named = ", ".join(v for v in allowed if v)
        raise ConfigError(f"MUJOCO_GL={given!r} is not a value MuJoCo accepts (one of "
                          f"{named}; egl for headless rendering), or unset it")
