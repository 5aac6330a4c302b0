"""Golden recordings read by @mcap/core (Foxglove's TypeScript MCAP library), not by qhil's writer.

`tests/mcap_js/read_summary.mjs` opens each file with @mcap/core's indexed reader (footer, summary
section, chunk indexes, zstd chunks via fzstd) and prints what it found.  Expected values:
- for every golden, the per-topic counts equal those of the `mcap` Python package's non-seeking
  StreamReader, which walks the records front to back: two readers of different code agree;
- for `nominal.mcap` (120 s of the Brighton-Edinburgh flight, CAN FD), the counts follow from the
  scenario's rates alone: 200 Hz IMU -> 24000 frames, 2 Hz windows -> 240 per cold-atom sensor,
  10 Hz altimeter -> 1200, 10 Hz solutions -> 1200 LocationFix messages; the first fix lies at
  Brighton (50.8374669 N, 0.1412091 W, scenario file) within 0.1 s of flight at 100 m/s.
`.ci/run` installs the reader with `npm ci --prefix tests/mcap_js`; without Node it skips.
"""
import json
import math
import shutil
import subprocess
from collections import Counter
from pathlib import Path

import pytest
from mcap.stream_reader import StreamReader
from mcap.records import Channel, Message

HERE = Path(__file__).parent
JS = HERE / "mcap_js"
GOLDENS = sorted((HERE.parent / "recordings").glob("*.mcap"))
pytestmark = pytest.mark.skipif(shutil.which("node") is None or not (JS / "node_modules" / "@mcap" / "core").exists(),
                                reason="Node.js or tests/mcap_js/node_modules missing (npm ci --prefix tests/mcap_js)")


def _js_summary(path: Path) -> dict:
    out = subprocess.run(["node", str(JS / "read_summary.mjs"), str(path)], capture_output=True, text=True,
                         timeout=120, check=True)
    return json.loads(out.stdout)


def _stream_counts(path: Path) -> Counter:
    topics, counts = {}, Counter()
    with open(path, "rb") as f:
        for rec in StreamReader(f, skip_magic=False).records:
            if isinstance(rec, Channel):
                topics[rec.id] = rec.topic
            elif isinstance(rec, Message):
                counts[topics[rec.channel_id]] += 1
    return counts


@pytest.mark.parametrize("path", GOLDENS, ids=[p.name for p in GOLDENS])
def test_typescript_reader_agrees_with_stream_reader(path):
    js = _js_summary(path)
    assert js["counts"] == dict(_stream_counts(path))
    assert js["schemas"]["/nav/location"] == ["foxglove.LocationFix", "jsonschema", "json"]
    assert "qhil" in js["metadata"]
    assert js["logOrdered"]


def test_nominal_counts_follow_from_the_scenario_rates():
    js = _js_summary(HERE.parent / "recordings" / "nominal.mcap")
    c = js["counts"]
    duration_s = 120
    assert c["/can/virtual"] == 200 * duration_s
    assert c["qhil/qhil1/cold_atom/gyro"] == c["qhil/qhil1/cold_atom/accel"] == 2 * duration_s
    assert c["qhil/qhil1/altimeter"] == 10 * duration_s
    assert c["/nav/location"] == c["qhil/qhil1/nav/solution"] == 10 * duration_s
    first, last = js["locationFix"]
    assert first["timestamp"] == {"sec": 0, "nsec": 100_000_000}
    step_deg = 100.0 * 0.1 / 111_000.0  # 0.1 s at 100 m/s, in degrees of arc
    assert abs(first["latitude"] - 50.8374669) < 2 * step_deg
    assert abs(first["longitude"] - (-0.1412091)) < 2 * step_deg / math.cos(math.radians(50.84))
    assert abs(first["altitude"] - 3000.0) < 1.0
    assert last["timestamp"]["sec"] == duration_s
    # 12 km flown: the last fix is 12 km from Brighton, to 1 %
    dn = (last["latitude"] - 50.8374669) * 111_200.0
    de = (last["longitude"] + 0.1412091) * 111_200.0 * math.cos(math.radians(50.9))
    assert math.hypot(dn, de) == pytest.approx(100.0 * duration_s, rel=0.01)
