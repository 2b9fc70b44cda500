"""Write the kinematic-only copies in this folder from the full robot descriptions.

    python tests/data/urdf/make_kinematic.py /work/shared/urdf /work/shared/realdata/panda-mukca

Removes every <visual>, <collision> and <inertial> element (with the indentation and line
break around it) and nothing else: comments, links, joints, limits, transmissions and gazebo
tags stay byte for byte. A comment after the XML declaration says so (licences: README.md).
"""

import sys
import xml.parsers.expat
from pathlib import Path

FILES = {
    "ur5_robot.urdf": "ur5_robot.urdf of example-robot-data 6.0.0 (robots/ur_description)",
    "panda.urdf": "panda.urdf of example-robot-data 6.0.0 (robots/panda_description)",
    "kinova.urdf": "kinova.urdf of example-robot-data 6.0.0 (robots/kinova_description)",
    "panda_mukca.urdf": "urdf/panda.urdf of MUKCa, platonics-delft/kinematics_calibration",
}
DROP = ("visual", "collision", "inertial")


def strip(data: bytes) -> bytes:
    spans, depth_in_drop = [], []
    parser = xml.parsers.expat.ParserCreate()

    def start(tag, attrs):
        depth_in_drop.append((tag, parser.CurrentByteIndex))

    def end(tag):
        name, begin = depth_in_drop.pop()
        if name in DROP and not any(t in DROP for t, _ in depth_in_drop):
            at = parser.CurrentByteIndex
            if data[at : at + 2] == b"</":
                at = data.index(b">", at) + 1
            spans.append((begin, at))

    parser.StartElementHandler, parser.EndElementHandler = start, end
    parser.Parse(data, True)
    out, last = bytearray(), 0
    for begin, end in spans:
        line = data.rfind(b"\n", 0, begin) + 1
        if data[line:begin].strip() == b"" and data[end : end + 1] == b"\n":
            begin, end = line, end + 1  # the whole line
        out += data[last:begin]
        last = end
    return bytes(out + data[last:])


def main(folders):
    here = Path(__file__).parent
    for name, origin in FILES.items():
        source = next(Path(f) / name for f in folders if (Path(f) / name).exists())
        data = strip(source.read_bytes())
        note = (
            f"<!-- Kinematic-only copy of {origin}: <visual>, <collision> and <inertial> "
            "elements removed for jaxcal's tests (see README.md for source and licence). -->\n"
        ).encode()
        head = data.index(b"?>") + 2 if data.startswith(b"<?xml") else 0
        newline = data.index(b"\n", head) + 1 if head else 0
        (here / name).write_bytes(data[:newline] + note + data[newline:])


if __name__ == "__main__":
    main(sys.argv[1:])
