"""
The large-image Fast DDS profile, applied by the project's executables unless told not to.

With Fast DDS's default transports about half of the ~1 MB best-effort camera frames are
lost between two processes on one host (UDP fragments overflow the socket buffers), and
with some set-ups none arrive at all. ``config/fastdds.xml`` (a large shared-memory
segment, larger UDP buffers) carries them whole. The node and the replayer set it as
``FASTRTPS_DEFAULT_PROFILES_FILE`` before ``rclpy.init`` when the user has named no
profile of their own, the RMW is Fast DDS (the default), and
``GRASP_PERCEPTION_FASTDDS_PROFILE`` is not ``0``. No rclpy import: it must run first.
"""
from __future__ import annotations

import os
from pathlib import Path
import sys
from typing import MutableMapping

PROFILE_VARIABLES = ('FASTRTPS_DEFAULT_PROFILES_FILE', 'FASTDDS_DEFAULT_PROFILES_FILE')
SWITCH_VARIABLE = 'GRASP_PERCEPTION_FASTDDS_PROFILE'
_RELATIVE = Path('share') / 'grasp_perception' / 'config' / 'fastdds.xml'


def fastdds_profile_path() -> Path:
    """
    Return the shipped profile: in a source checkout, a pip prefix or a colcon install.

    Raises FileNotFoundError naming the places looked at.
    """
    package = Path(__file__).resolve().parents[1]          # .../grasp_perception
    candidates = [package.parent / 'config' / 'fastdds.xml',   # source checkout
                  Path(sys.prefix) / _RELATIVE]                # pip install (data_files)
    # colcon: <prefix>/lib/pythonX.Y/site-packages/grasp_perception -> <prefix>/share/...
    candidates += [parent / _RELATIVE for parent in package.parents[:5]]
    for path in candidates:
        if path.is_file():
            return path
    raise FileNotFoundError('Fast DDS profile fastdds.xml not found in '
                            + ', '.join(str(p) for p in candidates))


def apply_default_profile(environ: MutableMapping[str, str] = os.environ) -> Path | None:
    """
    Set the shipped profile in ``environ`` when nothing says otherwise; return it or None.

    None when a profile is already named, another RMW is selected, or
    ``GRASP_PERCEPTION_FASTDDS_PROFILE=0``.
    """
    if environ.get(SWITCH_VARIABLE, '1') == '0' or any(v in environ for v in PROFILE_VARIABLES):
        return None
    if environ.get('RMW_IMPLEMENTATION', 'rmw_fastrtps_cpp') != 'rmw_fastrtps_cpp':
        return None
    try:
        path = fastdds_profile_path()
    except FileNotFoundError:
        return None  # an install without it still runs, with the default transports
    environ['FASTRTPS_DEFAULT_PROFILES_FILE'] = str(path)
    return path
