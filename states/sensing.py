"""What the gripper's IR sensors can see of a berry, from its measured box: pure geometry.

The three IR sensors sit ``gripper.ir_height`` below the tool point (the open fingertips)
and see a berry whose body spans their height. A berry shorter than that distance, or a
tool point not high enough above its bottom, leaves them blind to a berry that is there.
"""

from __future__ import annotations


def ir_sees(tool_z: float, bottom_z: float, top_z: float, ir_height: float,
            margin: float) -> bool:
    """Whether IR sensors ``ir_height`` below a tool point at ``tool_z`` lie at least
    ``margin`` inside a berry spanning ``[bottom_z, top_z]`` (a berry hanging there)."""
    z = tool_z - ir_height
    return bottom_z + margin <= z <= top_z - margin
