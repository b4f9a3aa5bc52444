"""run.mcap in every run record (`firmware_py.runtime.mcap_record`): read back with the
`mcap` library (topics, schemas, one message per cycle, times in order, the same numbers
as telemetry.csv), the bearings and their inlier flags, the true pose and the scene
(protobuf, decoded here by wire format), `tt1d simulate --record`, failures that must not
cost the CSV, the layout in config/, the benchmark, and one `tt1d hil` run."""

from __future__ import annotations

import importlib.util
import json
import math
import os
import re
import signal
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from mcap.reader import make_reader

from firmware_py.app.cli import main as cli_main
from firmware_py.app.config import Tt1dConfig, validate_config
from firmware_py.app.foxglove_layout import LAYOUT_FILE, layout_json
from firmware_py.app.wiring import build_loop
from firmware_py.core.clock import SimClock
from firmware_py.core.ports import CapturedFrame, FrameGrabber
from firmware_py.core.schema import parse_yaml
from firmware_py.data import data_file
from firmware_py.runtime.mcap_read import read_mcap_telemetry
from firmware_py.runtime.mcap_record import McapRecord
from firmware_py.runtime.records import RunRecord, read_events, read_telemetry
from firmware_py.runtime.snapshot import CycleSnapshot, ImageTap
from firmware_py.runtime.telemetry import FRAME_PERIOD_S, IMAGE_PERIOD_S
from firmware_py.runtime.telemetry_channels import TOPIC_NAMES, TOPICS

ROOT = Path(__file__).resolve().parents[1]
PER_CYCLE = ("/tt1d/cmd_vel", "/tt1d/tensor", "/tt1d/control", "/tt1d/timing",
             "/tt1d/diagnostics")
WALL_NS = 1_800_000_000_000_000_000


# ----------------------------------------------------------------------------- helpers
def _varint(b: bytes, i: int) -> tuple[int, int]:
    x = shift = 0
    while True:
        c = b[i]
        i += 1
        x |= (c & 0x7F) << shift
        shift += 7
        if not c & 0x80:
            return x, i


def pb(data: bytes) -> dict[int, list]:
    """Protobuf wire format: field number -> values (bytes for length-delimited)."""
    out: dict[int, list] = {}
    i = 0
    while i < len(data):
        key, i = _varint(data, i)
        field, wire = key >> 3, key & 7
        if wire == 0:
            v, i = _varint(data, i)
        elif wire == 1:
            v = struct.unpack_from("<d", data, i)[0]
            i += 8
        elif wire == 2:
            n, i = _varint(data, i)
            v, i = data[i:i + n], i + n
        elif wire == 5:
            v = struct.unpack_from("<f", data, i)[0]
            i += 4
        else:
            raise ValueError(f"wire type {wire}")
        out.setdefault(field, []).append(v)
    return out


def vector(data: bytes) -> tuple[float, float, float]:
    f = pb(data)
    return tuple(f.get(k, [0.0])[0] for k in (1, 2, 3))


def sim_config(tmp_path, **transport) -> Tt1dConfig:
    data = parse_yaml(data_file("default.yaml").read_text(encoding="utf-8"))
    data["transport"].update(transport)
    data["logging"]["root_dir"] = str(tmp_path / "runs")
    return validate_config(data)


def run_sim(tmp_path, cycles: int, **transport):
    """A sim run of ``cycles`` cycles on a simulated clock with a threaded record whose
    MCAP starts at `WALL_NS`; (built, true poses per cycle)."""
    cfg = sim_config(tmp_path, **transport)
    clock = SimClock(0.0)
    rec = RunRecord.create(cfg.logging.root_dir, {"test": True}, name="run",
                           flush_interval=cfg.logging.flush_interval, wall_ns=WALL_NS)
    built = build_loop(cfg, clock=clock, record=rec)
    poses = []
    orig = rec.cycle

    def cycle(row, snapshot=None):
        poses.append(built.transport.truth())
        orig(row, snapshot)

    rec.cycle = cycle
    built.loop.run(max_cycles=cycles)
    return built, poses


def messages(path: Path) -> list[tuple[str, str, str, int, bytes]]:
    """(topic, schema name, message encoding, log time, data) in file order."""
    out = []
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        for schema, channel, msg in reader.iter_messages(log_time_order=False):
            out.append((channel.topic, schema.name, channel.message_encoding, msg.log_time,
                        msg.data))
    return out


def by_topic(msgs, topic):
    return [m for m in msgs if m[0] == topic]


def check_json_schema(payload: dict, schema: dict) -> None:
    """Every property present and of its declared type(s); nothing undeclared."""
    props = schema["properties"]
    assert set(payload) == set(props), (set(payload) ^ set(props))
    kinds = {"number": (int, float), "integer": (int,), "boolean": (bool,), "string": (str,),
             "array": (list,), "null": (type(None),)}
    for key, value in payload.items():
        types = props[key].get("type", [])
        types = [types] if isinstance(types, str) else types
        ok = any(isinstance(value, kinds[t]) and not (t in ("number", "integer")
                                                        and isinstance(value, bool))
                 for t in types)
        assert ok, f"{key}={value!r} is not {types}"


# ----------------------------------------------------------------------------- the record
@pytest.fixture(scope="module")
def sim_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("mcap")
    built, poses = run_sim(tmp, 240)
    return built, poses, built.record.path


def test_topics_schemas_and_one_message_per_cycle(sim_run):
    built, _, run_dir = sim_run
    cycles = built.loop.cycles
    assert cycles == 240 == len(read_telemetry(run_dir)["t"])
    with open(run_dir / "run.mcap", "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        header = reader.get_header()
        attachments = list(reader.iter_attachments())
        metadata = list(reader.iter_metadata())
    assert header.profile == "tt1d"
    assert [a.name for a in attachments] == ["config.yaml"]
    assert metadata[0].name == "tt1d" and metadata[0].metadata["start_wall_ns"] == str(WALL_NS)
    topics = {c.topic: c for c in summary.channels.values()}
    expected = set(TOPIC_NAMES) - {"/tt1d/camera"}   # no camera in the sim
    assert set(topics) == expected
    declared = {t.name: t for t in TOPICS}
    for name, ch in topics.items():
        schema = summary.schemas[ch.schema_id]
        assert schema.name == declared[name].schema_name
        if isinstance(declared[name].schema, dict):
            assert (ch.message_encoding, schema.encoding) == ("json", "jsonschema")
            assert json.loads(schema.data) == declared[name].schema
        else:
            assert (ch.message_encoding, schema.encoding) == ("protobuf", "protobuf")
            assert schema.name.startswith("foxglove.") and schema.data
    counts = {ch.topic: summary.statistics.channel_message_counts[cid]
              for cid, ch in summary.channels.items()}
    for topic in (*PER_CYCLE, "/tt1d/truth", "/tt1d/tf"):
        assert counts[topic] == cycles, topic
    summary_json = json.loads((run_dir / "summary.json").read_text())
    assert counts["/tt1d/phase"] == len(summary_json["transitions"]) >= 3
    assert counts["/tt1d/log"] == len(read_events(run_dir))
    tel = read_telemetry(run_dir)
    expected, last, due = 0, None, -math.inf      # new frames, at most FRAME_PERIOD_S apart
    for t, seq in zip(tel["t"], tel["frame_seq"], strict=True):
        if not math.isnan(seq) and seq != last and t >= due:
            expected, last, due = expected + 1, seq, t + FRAME_PERIOD_S - 1e-6
    assert counts["/tt1d/bearings"] == counts["/tt1d/rays"] == expected > cycles / 5
    assert 1 <= counts["/tt1d/scene"] <= 1 + cycles / (2.0 * built.loop.config.rate_hz) + 1


def test_times_are_in_order_and_on_the_loop_clock(sim_run):
    built, _, run_dir = sim_run
    msgs = messages(run_dir / "run.mcap")
    times = [m[3] for m in msgs]
    assert times == sorted(times)
    period_ns = 1e9 / built.loop.config.rate_hz
    for topic in PER_CYCLE:
        got = [json.loads(m[4]) for m in by_topic(msgs, topic)]
        assert [p["cycle"] for p in got] == list(range(built.loop.cycles))
        for (_, _, _, log_time, _), p in zip(by_topic(msgs, topic), got, strict=True):
            assert log_time == WALL_NS + round(p["t"] * 1e9)
            assert abs(p["t"] * 1e9 - p["cycle"] * period_ns) < 1e3
    schemas = {t.name: t.schema for t in TOPICS}
    for topic in (*PER_CYCLE, "/tt1d/phase", "/tt1d/bearings"):
        for m in by_topic(msgs, topic)[:50]:
            check_json_schema(json.loads(m[4]), schemas[topic])


def test_the_mcap_alone_gives_the_csv_columns_exactly(sim_run):
    _, _, run_dir = sim_run
    csv_cols = read_telemetry(run_dir)
    mcap_cols, truncated = read_mcap_telemetry(run_dir)
    assert truncated is None
    assert list(mcap_cols) == list(csv_cols)
    for name, values in csv_cols.items():
        if name == "phase":
            assert mcap_cols[name] == values
        else:
            np.testing.assert_array_equal(np.asarray(mcap_cols[name]), np.asarray(values),
                                          err_msg=name)


def test_bearings_carry_the_frame_and_the_estimates_inliers(sim_run):
    _, _, run_dir = sim_run
    msgs = messages(run_dir / "run.mcap")
    tensor = {p["cycle"]: p for p in (json.loads(m[4]) for m in by_topic(msgs, "/tt1d/tensor"))}
    cycle_at = {m[3]: json.loads(m[4])["cycle"] for m in by_topic(msgs, "/tt1d/tensor")}
    flagged = 0
    for m in by_topic(msgs, "/tt1d/bearings"):
        b = json.loads(m[4])
        assert len(b["ids"]) == len(b["bearings_rad"]) == len(b["inlier"]) > 0
        assert len(set(b["ids"])) == len(b["ids"])
        assert all(-math.pi <= x <= math.pi for x in b["bearings_rad"])
        est = tensor[cycle_at[m[3]]]
        flags = [f for f in b["inlier"] if f is not None]
        if flags:
            flagged += 1
            assert sum(flags) == est["inliers"]
            assert len(flags) == est["n_triplets"]
    assert flagged > 0.5 * len(by_topic(msgs, "/tt1d/bearings")) > 20
    stages = {p["stage"] for p in tensor.values()}
    assert {"baseline", "resection"} <= stages


def test_truth_and_tf_are_the_true_pose_in_the_world_frame(sim_run):
    _, poses, run_dir = sim_run
    msgs = messages(run_dir / "run.mcap")
    truth, tf = by_topic(msgs, "/tt1d/truth"), by_topic(msgs, "/tt1d/tf")
    assert len(truth) == len(tf) == len(poses)
    for k in (0, len(poses) // 2, len(poses) - 1):
        x, z, phi = poses[k]
        f = pb(truth[k][4])
        assert f[2] == [b"world"]
        pose = pb(f[3][0])
        assert vector(pose[1][0])[:2] == pytest.approx((x, z))
        q = pb(pose[2][0])
        yaw = 2.0 * math.atan2(q.get(3, [0.0])[0], q[4][0])
        assert math.remainder(yaw - (phi + math.pi / 2), 2 * math.pi) == pytest.approx(0.0,
                                                                                    abs=1e-9)
        t = pb(tf[k][4])
        assert (t[2], t[3]) == ([b"world"], [b"base_link"])
        assert vector(t[4][0])[:2] == pytest.approx((x, z))


def test_scene_has_landmarks_target_rays_and_path(sim_run):
    built, _, run_dir = sim_run
    msgs = messages(run_dir / "run.mcap")
    scene = pb(by_topic(msgs, "/tt1d/scene")[0][4])
    entities = {pb(e)[3][0]: pb(e) for e in scene[2]}
    assert set(entities) == {b"target", b"landmarks"}
    landmarks = entities[b"landmarks"]
    ids, points = built.transport.landmarks
    assert len(landmarks[9]) == len(ids)                    # one sphere per landmark
    first = vector(pb(pb(landmarks[9][0])[1][0])[1][0])      # sphere pose position
    assert first[:2] == pytest.approx(tuple(points[0]))
    assert len(entities[b"target"][7]) == 1                 # the target arrow
    rays = [pb(pb(m[4])[2][0]) for m in by_topic(msgs, "/tt1d/rays")]
    assert rays and all(r[2] == [b"base_link"] and r[3] == [b"rays"] for r in rays)
    assert max(len(r.get(11, [])) for r in rays) >= 2       # inlier and outlier lines
    path = pb(pb(by_topic(msgs, "/tt1d/path")[-1][4])[2][0])
    assert path[2] == [b"world"] and len(path[11]) == 1


# ----------------------------------------------------------------------------- failures
def test_a_failing_probe_or_publisher_costs_the_mcap_detail_not_the_csv(tmp_path, caplog):
    cfg = sim_config(tmp_path)
    built = build_loop(cfg, clock=SimClock(0.0), record_threaded=False)
    rec = built.record

    def broken():
        raise RuntimeError("probe broke")

    rec.attach(truth=broken)                                 # the true pose's probe
    built.loop.run(max_cycles=20)
    assert len(read_telemetry(rec.path)["t"]) == 20
    cols, _ = read_mcap_telemetry(rec.path)
    assert len(cols["t"]) == 20                              # per-cycle topics without it
    assert sum("probe failed" in r.message for r in caplog.records) == 1

    caplog.clear()
    built = build_loop(cfg, clock=SimClock(0.0), record_threaded=False)
    built.record.telemetry.publisher.cycle = broken
    built.loop.run(max_cycles=10)
    assert len(read_telemetry(built.record.path)["t"]) == 10
    assert sum("cannot write the cycle" in r.message for r in caplog.records) == 1


def test_a_record_without_mcap_writes_none(tmp_path):
    rec = RunRecord.create(tmp_path, {}, mcap=False, threaded=False)
    rec.cycle({"t": 0.0, "cycle": 0})
    rec.event(0.0, "phase", "idle -> arming")
    rec.close({"result": "stopped"})
    assert rec.telemetry is None and not (rec.path / "run.mcap").exists()
    assert len(read_telemetry(rec.path)["t"]) == 1


# ----------------------------------------------------------------------------- simulate
def test_simulate_record_writes_a_run_record_with_truth_and_bearings(tmp_path, capsys):
    code = cli_main(["simulate", "--initial=-1,-3,-15", "--tensor", "bearings", "--rate", "20",
                     "--landmarks", "60", "--duration", "8", "--record", str(tmp_path)])
    out = capsys.readouterr().out
    assert code in (0, 1)
    (run_dir,) = tmp_path.iterdir()
    assert f"run record   {run_dir}" in out
    rows = len(read_telemetry(run_dir)["t"])
    assert rows == 8 * 20 + 1
    with open(run_dir / "run.mcap", "rb") as fh:
        s = make_reader(fh).get_summary()
    counts = {ch.topic: s.statistics.channel_message_counts[cid]
              for cid, ch in s.channels.items()}
    for topic in (*PER_CYCLE, "/tt1d/truth"):
        assert counts[topic] == rows, topic
    assert counts["/tt1d/bearings"] == 8 / FRAME_PERIOD_S + 1    # a frame every 0.05 s
    phases = [e for e in read_events(run_dir) if e["kind"] == "phase"]
    assert counts["/tt1d/scene"] >= 1 and counts["/tt1d/phase"] == len(phases) >= 1
    assert phases[0]["source"] == "idle"
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["cycles"] == rows and summary["result"] == "stopped"   # the 8 s limit
    config = yaml.safe_load((run_dir / "config.yaml").read_text())
    assert config["transport"]["kind"] == "sim" and config["transport"]["seed"] == 0
    mcap_cols, _ = read_mcap_telemetry(run_dir)
    np.testing.assert_array_equal(mcap_cols["T112"], read_telemetry(run_dir)["T112"])


# ----------------------------------------------------------------------------- layout
def _strings(node):
    """Every string of a JSON document, keys included."""
    if isinstance(node, dict):
        for k, v in node.items():
            yield k
            yield from _strings(v)
    elif isinstance(node, list):
        for v in node:
            yield from _strings(v)
    elif isinstance(node, str):
        yield node


def test_the_shipped_layout_is_the_generated_one_and_names_real_fields():
    shipped = data_file(LAYOUT_FILE).read_text(encoding="utf-8")
    assert shipped == layout_json(), "regenerate: python -m firmware_py.app.foxglove_layout"
    layout = json.loads(shipped)
    assert layout["version"] == 1
    schemas = {t.name: t.schema for t in TOPICS}
    used = set()
    for ref in (s for s in _strings(layout) if s.startswith("/tt1d/")):
        topic, _, path = ref.partition(".")
        assert topic in schemas, ref
        used.add(topic)
        if path and isinstance(schemas[topic], dict):
            assert path in schemas[topic]["properties"], ref
    assert {"/tt1d/scene", "/tt1d/rays", "/tt1d/path", "/tt1d/tensor", "/tt1d/cmd_vel",
            "/tt1d/control", "/tt1d/log", "/tt1d/diagnostics", "/tt1d/camera"} <= used
    kinds = {s for s in _strings(layout) if s in ("ThreeDee", "Plot", "Log",
                                                   "StateTransitions", "Image")}
    assert kinds == {"ThreeDee", "Plot", "Log", "StateTransitions", "Image"}


# ----------------------------------------------------------------------------- bench
def _bench_module(name: str):
    spec = importlib.util.spec_from_file_location(f"bench_{name}", ROOT / "bench" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_mcap_bench_runs_short_and_reports_cost_and_size(capsys):
    mod = _bench_module("mcap_record")
    assert mod.main(["--duration", "2", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["cycles"] == 100
    assert out["cpu_mean_ms"] > 0 and out["mb_per_min"] > 0
    assert out["messages"]["/tt1d/cmd_vel"] == 100
    assert mod.main(["--duration", "1"]) == 0
    assert "CPU per cycle, mean (ms)" in capsys.readouterr().out


# ----------------------------------------------------------------------------- HIL
@pytest.mark.hil
def test_tt1d_hil_record_has_run_mcap_with_the_simulators_truth(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, "-m", "firmware_py.app.cli", "hil", "--json", "--run-root",
           str(tmp_path), "--time-scale", "3", "--max-wall-time", "45"]
    p = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=60,
                       check=False)
    summary = json.loads(p.stdout.strip().splitlines()[-1])
    run_dir = Path(summary["run_dir"])
    rows = len(read_telemetry(run_dir)["t"])
    with open(run_dir / "run.mcap", "rb") as fh:
        s = make_reader(fh).get_summary()
    counts = {ch.topic: s.statistics.channel_message_counts[cid]
              for cid, ch in s.channels.items()}
    assert rows == summary["cycles"] > 50
    for topic in PER_CYCLE:
        assert counts[topic] == rows, topic
    assert rows - 50 <= counts["/tt1d/truth"] <= rows      # once the first status came
    assert counts["/tt1d/bearings"] > 10 and counts["/tt1d/phase"] >= 3
    msgs = messages(run_dir / "run.mcap")
    final = pb(pb(by_topic(msgs, "/tt1d/truth")[-1][4])[3][0])
    x, z, _ = vector(final[1][0])
    fp = summary["final_pose"]
    assert math.hypot(x - fp["x"], z - fp["z"]) < 0.05


# ----------------------------------------------------------------------------- camera
class Grabber(FrameGrabber):
    """A camera whose frames are a moving gradient (h, w) uint8, one per grab."""

    def __init__(self, h: int = 120, w: int = 160):
        self.seq = 0
        self.shape = (h, w)

    def grab(self) -> CapturedFrame:
        self.seq += 1
        y, x = np.mgrid[0:self.shape[0], 0:self.shape[1]]
        image = ((x + y + 7 * self.seq) % 256).astype(np.uint8)
        return CapturedFrame(image=image, stamp=0.02 * self.seq, seq=self.seq)


def test_camera_frames_go_out_as_jpeg_at_a_reduced_rate(tmp_path):
    from firmware_py.app.hil.run import encode_jpeg

    tap = ImageTap(Grabber())
    rec = McapRecord(tmp_path / "run.mcap", wall_ns=WALL_NS)
    rec.publisher.image_encoder = encode_jpeg
    for k in range(100):                                    # 2 s at 50 Hz
        frame = tap.grab()
        assert tap.latest is frame
        rec.publisher.cycle({"t": 0.02 * k, "cycle": k}, CycleSnapshot(image=tap.latest))
    rec.publisher.cycle({"t": 2.0, "cycle": 100}, CycleSnapshot(image=tap.latest))
    rec.publisher.cycle({"t": 2.6, "cycle": 101}, CycleSnapshot(image=tap.latest))  # not new
    rec.close()
    images = by_topic(messages(tmp_path / "run.mcap"), "/tt1d/camera")
    assert [m[1] for m in images][:1] == ["foxglove.CompressedImage"]
    times = [(m[3] - WALL_NS) / 1e9 for m in images]
    assert times == pytest.approx([0.0, 0.5, 1.0, 1.5, 2.0])
    assert IMAGE_PERIOD_S == 0.5
    f = pb(images[-1][4])
    assert f[4] == [b"camera"] and f[3] == [b"jpeg"] and f[2][0][:2] == b"\xff\xd8"
    decoded = cv2.imdecode(np.frombuffer(f[2][0], np.uint8), cv2.IMREAD_GRAYSCALE)
    assert decoded.shape == (120, 160)


@pytest.mark.hil
def test_tt1d_hil_rendered_camera_goes_to_the_record_and_the_live_view(tmp_path):
    """``tt1d hil --camera rendered --live 127.0.0.1:0``: JPEG frames in run.mcap, and a
    client on the announced port gets them live (bounded: 13 wall s of run)."""
    client_mod = _bench_module("foxglove_client")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(
        [sys.executable, "-m", "firmware_py.app.cli", "hil", "--camera", "rendered",
         "--time-scale", "1", "--max-wall-time", "13", "--run-root", str(tmp_path),
         "--live", "127.0.0.1:0"], cwd=ROOT, env=env, stdout=subprocess.PIPE,
        stderr=subprocess.PIPE, text=True, start_new_session=True)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(proc.stderr), daemon=True)
    reader.start()
    try:
        port = None
        deadline = time.monotonic() + 30.0
        while port is None and time.monotonic() < deadline and proc.poll() is None:
            found = [re.search(r"live: ws://127\.0\.0\.1:(\d+)", ln) for ln in list(lines)]
            port = next((int(m.group(1)) for m in found if m), None)
            time.sleep(0.05)
        assert port, "".join(lines)[-2000:]
        client = client_mod.connect("127.0.0.1", port, timeout=10.0, min_channels=5)
        try:
            op = client.read_until(lambda op: op["op"] == "message"
                                   and op["topic"] == "/tt1d/camera", 20.0)
            assert op["payload"]
        except (TimeoutError, client_mod.ProtocolError) as exc:
            raise AssertionError(f"{exc}; counts {client.counts}; stderr "
                                 f"{''.join(lines)[-2000:]}") from None
        finally:
            client.close()
        out = proc.stdout.read()             # stderr is the reader thread's
        proc.wait(timeout=60)
        reader.join(5.0)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    found = re.search(r"run record: (\S+)", out)
    assert found, f"{out}\n{''.join(lines)[-2000:]}"
    run_dir = Path(found.group(1))
    camera = by_topic(messages(run_dir / "run.mcap"), "/tt1d/camera")
    rows = len(read_telemetry(run_dir)["t"])
    assert 5 <= len(camera) <= rows
    f = pb(camera[-1][4])
    image = cv2.imdecode(np.frombuffer(f[2][0], np.uint8), cv2.IMREAD_UNCHANGED)
    assert image is not None and image.size > 1000
