"""Real-time HIL soaks: the closed part at 1 kHz on a stream read from disk, 4 UTs, for 10 min and 1 h.

Slow: each runs as long as it says. The telemetry is read from the stream's memory-mapped
store under ``$PREX_STREAM_DIR``; the 1-h soak replays a 60-s stream (a whole hour of 4 UTs
would be ~26 GB and ~2 h of computing before the hour of pacing), and the 40x40 case a 30-s
one (10 min of it would be ~100 GB). Replayed, the pacing, the closed part and the links run
the whole time; the telemetry repeats with the stream's period.
They check behaviour only: every AO frame the plant published reached the receiver as a
complete frame set, and the plant ran its whole schedule. The tick lateness against a bare
sleep loop is the benchmark's figure (``benchmarks/bench_realtime_hil.py``, which these reuse).
"""
from __future__ import annotations

import importlib
import json
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[2] / "benchmarks" / "bench_realtime_hil.py"


def _bench():
    # Imported by name from its folder, so that the spawned plant process can import it too
    # (spawn's children start with the parent's sys.path).
    if str(BENCH.parent) not in sys.path:
        sys.path.insert(0, str(BENCH.parent))
    return importlib.import_module(BENCH.stem)


@pytest.mark.slow
@pytest.mark.parametrize("case, seconds, stream_seconds", [
    ("9x9", 600.0, None), ("9x9", 3600.0, 60.0),
    # A 10-min 40x40 stream of 4 UTs is ~100 GB: 30 s of it, replayed (the pacing and links run 10 min).
    ("40x40", 600.0, 30.0),
], ids=["9x9-10min", "9x9-1h", "40x40-10min-replayed"])
def test_realtime_closed_part_on_a_stream_drops_no_frame(case, seconds, stream_seconds):
    result = _bench().run_case(case, seconds, None, stream_seconds)
    print(json.dumps({k: v for k, v in result.items() if k != "rtc_counters"}))  # the figures, with -s
    assert result["frames_published"] == round(seconds * result["ao_hz"])
    assert result["frames_dropped"] == 0, result
    assert result["plant_tick_lateness"]["n"] == round(seconds * result["clock_hz"])
