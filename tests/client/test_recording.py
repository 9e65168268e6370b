"""uss-robot's run records (--record / --replay files): a round trip, a truncated tail, files that are not records."""

import numpy as np
import pytest
from PIL import Image
from uss_client import protocol as P
from uss_client.recording import MAGIC, Recorder, RecordError, read_records


def _smooth(seed: int, h: int = 48, w: int = 64) -> np.ndarray:
    rng = np.random.default_rng(seed)
    coarse = rng.integers(0, 256, (h // 8 + 1, w // 8 + 1, 3), dtype=np.uint8)
    return np.asarray(Image.fromarray(coarse).resize((w, h), Image.BILINEAR))


def test_record_round_trip_and_truncated_tail(tmp_path):
    path = tmp_path / "run.ussrec"
    frame = _smooth(1)
    with Recorder(path) as rec:
        rec.header({"type": "metadata", "views": 1}, "raw uint8 RGB")
        rec.write("start", prompt=P.box_prompt(1, 2, 3, 4), frames=[frame], timestamp=1.5, reply=None)
        rec.write("step", frames=[b"\xff\xd8jpeg"], timestamp=1.6, seq=1, reply={"type": "result"})
    records = list(read_records(path))
    assert [r["record"] for r in records] == ["header", "start", "step"]
    assert records[0]["metadata"]["views"] == 1 and records[0]["format"] == 1
    np.testing.assert_array_equal(records[1]["frames"][0], frame)
    assert records[2]["frames"] == [b"\xff\xd8jpeg"] and records[2]["timestamp"] == 1.6

    data = path.read_bytes()
    path.write_bytes(data[:-5])  # a run that crashed mid-write
    assert [r["record"] for r in read_records(path)] == ["header", "start"]
    with pytest.raises(RecordError, match="record 2 is cut short"):
        list(read_records(path, strict=True))
    with pytest.raises(ValueError, match="--record: cannot write"):
        Recorder(tmp_path / "no-such-folder" / "run.ussrec")
    path.write_bytes(b"PK\x03\x04" + data[len(MAGIC) :])
    with pytest.raises(RecordError, match="is not a uss-robot record"):
        list(read_records(path))
