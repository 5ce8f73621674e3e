"""`flexcart env`: the ROS environment as shell exports, for `eval "$(tools/flexcart env)"`."""
from __future__ import annotations

from ..graph import rosenv


def register(sub) -> None:
    p = sub.add_parser('env', help='print the ROS environment as shell exports',
                       description='Print the environment (library paths, AMENT_PREFIX_PATH, PYTHONPATH, '
                                   'discovery range) as shell exports: eval "$(tools/flexcart env)" lets you '
                                   'run the node executables by hand with --ros-args.')
    p.set_defaults(func=run)


def run(args) -> int:
    print(rosenv.shell_exports())
    return 0
