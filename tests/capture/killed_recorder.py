"""A recorder writing synthetic frames until it is killed (run as a subprocess)."""

import sys
from pathlib import Path

from capture.session import RecorderConfig
from tests.capture.support import record

if __name__ == "__main__":
    out, durable, truth = Path(sys.argv[1]), sys.argv[2] == "1", sys.argv[3] == "1"
    print("ready", flush=True)
    record(out, 100_000, config=RecorderConfig(durable=durable, writer_threads=2), gt=truth,
           size=96)  # fmt: skip
