"""Print a run's TensorBoard scalars as JSON lines: `python benchmarks/tb_scalars.py RUN_DIR [TAG_PREFIX...]`."""

import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import common  # noqa: E402

if __name__ == "__main__":
    for tag, series in common.read_scalars(sys.argv[1], sys.argv[2:]).items():
        print(json.dumps({"tag": tag, **series}))
