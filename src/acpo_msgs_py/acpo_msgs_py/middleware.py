"""The stack's Fast DDS profile (``fastdds_profiles.xml`` beside this file), chosen per process.

Fast DDS reads its XML profiles once, when the process creates its first participant (in
``rclpy.init``), from the file named by ``FASTRTPS_DEFAULT_PROFILES_FILE``, else from
``DEFAULT_FASTRTPS_PROFILES.xml`` in the working directory. :func:`use_stack_profile`, called
by every entry point of the stack before ``rclpy.init``, points that variable at the stack's
file, which sets two timings of reliable writers (the file says which and why: fewer wakes of
Fast DDS's event thread per lock-step message, with no QoS policy changed). It does nothing
when the user has chosen profiles already (either variable set, or the working directory's
file present), when the process runs another middleware (``RMW_IMPLEMENTATION``), or when
``ACPO_FASTDDS_PROFILE=0``; the stack works the same without it, only slower across processes.
"""

from __future__ import annotations

import os
from pathlib import Path

#: The stack's profile file.
PROFILE = Path(__file__).with_name("fastdds_profiles.xml")
#: The variable Fast DDS 2.x reads; the second is the name Fast DDS 3 reads.
PROFILE_VARIABLES = ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE")
#: The file Fast DDS reads from the working directory when no variable names one.
CWD_PROFILE = "DEFAULT_FASTRTPS_PROFILES.xml"
#: The middlewares that read the file (the default, when ``RMW_IMPLEMENTATION`` is unset).
FASTDDS_RMWS = ("rmw_fastrtps_cpp", "rmw_fastrtps_dynamic_cpp")
SWITCH = "ACPO_FASTDDS_PROFILE"


def use_stack_profile(environ: dict[str, str] | None = None) -> str:
    """Point Fast DDS at the stack's profile unless something else decides (module docstring).
    Returns why it did or did not, in a few words (for logs and tests)."""
    env = os.environ if environ is None else environ
    if env.get(SWITCH, "1").strip().lower() in ("0", "false", "off", "no"):
        return f"off ({SWITCH}={env[SWITCH]})"
    rmw = env.get("RMW_IMPLEMENTATION", "").strip()
    if rmw and rmw not in FASTDDS_RMWS:
        return f"not used: RMW_IMPLEMENTATION={rmw}"
    for name in PROFILE_VARIABLES:
        if env.get(name):
            return f"not used: {name} is set ({env[name]})"
    if Path(CWD_PROFILE).exists():
        return f"not used: {CWD_PROFILE} in the working directory"
    if not PROFILE.is_file():  # an install without its package data
        return f"not used: {PROFILE} is missing"
    env[PROFILE_VARIABLES[0]] = str(PROFILE)
    return f"in use ({PROFILE.name})"
