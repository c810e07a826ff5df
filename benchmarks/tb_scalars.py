"""A run's TensorBoard scalars, read back without TensorBoard, for the benchmark scripts and tests.

python benchmarks/tb_scalars.py RUN_DIR [TAG_PREFIX...]     one JSON line per tag
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path
from typing import Sequence


def read_scalars(run_dir: str | os.PathLike, prefixes: Sequence[str] = ()) -> dict[str, dict[str, list]]:
    """{tag: {"steps": [...], "values": [...]}} of the scalars in a run's event files, in write
    order, for tags starting with one of `prefixes` (all if empty). Reads the TFRecord framing with
    tensorboardX's protos, so it needs no TensorBoard install."""
    import glob
    import struct

    from tensorboardX.proto import event_pb2

    out: dict[str, dict[str, list]] = {}
    for path in sorted(glob.glob(os.path.join(run_dir, "events.out.tfevents.*"))):
        data = Path(path).read_bytes()
        pos = 0
        while pos + 12 <= len(data):  # record: u64 length, u32 crc, payload, u32 crc
            (n,) = struct.unpack("<Q", data[pos : pos + 8])
            if pos + 12 + n + 4 > len(data):  # the last record, cut off by a kill: TensorBoard skips it too
                break
            event = event_pb2.Event.FromString(data[pos + 12 : pos + 12 + n])
            for v in event.summary.value:
                if v.HasField("simple_value") and (not prefixes or v.tag.startswith(tuple(prefixes))):
                    series = out.setdefault(v.tag, {"steps": [], "values": []})
                    series["steps"].append(int(event.step))
                    series["values"].append(float(v.simple_value))
            pos += 12 + n + 4
    return out


if __name__ == "__main__":
    for tag, series in read_scalars(sys.argv[1], sys.argv[2:]).items():
        print(json.dumps({"tag": tag, **series}))
