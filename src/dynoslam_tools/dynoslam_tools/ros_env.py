"""Environment every ROS process of the project runs with: DDS discovery stays on loopback."""

from __future__ import annotations

import os
import sys
from typing import MutableMapping

DISCOVERY_RANGE = 'ROS_AUTOMATIC_DISCOVERY_RANGE'
LOCALHOST = 'LOCALHOST'
FASTDDS_TRANSPORTS = 'FASTDDS_BUILTIN_TRANSPORTS'


def confine_to_localhost(env: MutableMapping[str, str] = os.environ) -> MutableMapping[str, str]:
    """Force ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` in ``env`` (default: this process) and return it.

    Must run before ``rclpy.init``. A different value set by the user is overridden with a warning:
    DDS traffic of this project never leaves the machine.

    Fast DDS is also told to use its UDPv4 transport (on loopback) instead of shared memory, unless the
    user chose a transport: under load its shared-memory transport lost samples of reliable topics here
    (1 to 4 consecutive ``predictions`` messages in 2 of 8 full test runs; none in 8 runs over UDPv4).
    """
    previous = env.get(DISCOVERY_RANGE)
    if previous not in (None, '', LOCALHOST):
        print(f'[dynoslam] overriding {DISCOVERY_RANGE}={previous} with {LOCALHOST}', file=sys.stderr)
    env[DISCOVERY_RANGE] = LOCALHOST
    env.setdefault(FASTDDS_TRANSPORTS, 'UDPv4')
    return env
