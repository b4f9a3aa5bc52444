"""`tt1d campaign` specs: validation (key-path errors, exit 2 before anything starts),
garbage input, the expansion into runs, run keys, the bundled campaigns; the
directory's refusal of another spec. No cluster is started here."""

from __future__ import annotations

import math

import pytest
import yaml

from firmware_py.app.campaign.spec import (
    MAX_RUNS,
    PRESETS,
    SpecError,
    bundled_campaigns,
    expand,
    load_spec,
    validate_spec,
)
from firmware_py.app.campaign.store import CampaignDir
from firmware_py.app.cli import main
from firmware_py.app.usage import UsageError
from firmware_py.data import preset

BASE = {"name": "t", "scale": "room", "poses": {"list": [[-0.55, -1.35, -35.0]]}}


def spec(**changes):
    return validate_spec({**BASE, **changes}, "t.yaml")


def problems(data) -> list[str]:
    with pytest.raises(SpecError) as info:
        validate_spec(data, "t.yaml")
    return info.value.problems


def test_per_pose_seeds_give_every_start_its_own_world_and_noise():
    """``seeds: per_pose``: the i-th start pose runs with seed i (a list crosses every pose
    with every seed, so one seed gives every pose the same world and noise draws)."""
    poses = {"random": {"count": 6, "radius_m": [3, 25], "seed": 2}}
    per_pose = expand(spec(poses=poses, seeds="per_pose"))
    crossed = expand(spec(poses=poses, seeds=[0]))
    assert [r.seed for r in per_pose] == list(range(6)) and {r.seed for r in crossed} == {0}
    assert [(r.x0, r.z0) for r in per_pose] == [(r.x0, r.z0) for r in crossed]
    assert len(expand(spec(poses=poses, seeds="per_pose", noise_deg=[0.2, 0.5]))) == 12


def test_presets_fill_what_the_file_leaves_out():
    s = spec()
    p = PRESETS["room"]
    # the rate is the room preset's (presets/room.yaml: the robot's 30 Hz loop)
    assert (s.rate_hz, s.duration_s, s.noise_deg, s.landmarks) == (30.0, 150.0, [0.2], [60])
    assert p.rate_hz == preset("room")["loop"]["rate_hz"]
    assert (s.success.position_m, s.success.heading_deg) == (0.03, 1.0)
    assert s.controller.tau == p.controller["tau"] == 12.0 and s.seeds == [0]
    s = spec(controller={"k_w": 2.0}, seeds=3, noise_deg=0.5, scale="paper")
    assert s.controller.k_w == 2.0 and s.controller.tau == 100.0   # paper: the defaults
    assert s.seeds == [0, 1, 2] and s.noise_deg == [0.5] and s.rate_hz == 20.0
    settings = s.settings()
    config = settings["config"]
    assert config["controller"]["strategy"] == "aligned" and config["preset"] == "paper"
    assert config["transport"]["world"]["min_radius"] == 10.0
    assert config["loop"]["rate_hz"] == config["transport"]["frame_rate_hz"] == 20.0
    # the paper preset's robot: the controller's own saturation, no acceleration limit
    assert config["robot"]["linear"]["x"] == {"max_velocity": 1.0, "max_acceleration": None}


def test_runs_are_the_product_in_order():
    s = spec(poses={"list": [[1, -2, 3], [-1, -2, 0]]}, noise_deg=[0.1, 0.3],
             outlier_ratio=[0.0, 0.2], landmarks=[30, 60], dropout_ratio=[0.0, 0.1], seeds=2)
    runs = expand(s)
    assert len(runs) == 2 * 2 * 2 * 2 * 2 * 2
    assert (runs[0].x0, runs[0].noise_deg, runs[0].seed) == (1.0, 0.1, 0)
    assert (runs[1].seed, runs[2].dropout_ratio, runs[-1].x0) == (1, 0.1, -1.0)
    keys = [r.key(s.settings()) for r in runs]
    assert len(set(keys)) == len(keys) and all(len(k) == 16 for k in keys)
    # a key names the run and everything it depends on
    other = spec(poses={"list": [[1, -2, 3], [-1, -2, 0]]}, noise_deg=[0.1, 0.3],
                 outlier_ratio=[0.0, 0.2], landmarks=[30, 60], dropout_ratio=[0.0, 0.1],
                 seeds=2, success={"position_m": 0.05, "heading_deg": 1.0})
    assert runs[0].key(other.settings()) != keys[0]
    assert expand(other)[0].key(other.settings()) == runs[0].key(other.settings())


def test_grid_leaves_out_the_target_and_random_is_seeded():
    s = spec(poses={"grid": {"x": [-2, 2, 3], "z": [-2, 2, 3], "phi_deg": [-180, 90, 4]}})
    poses = s.poses.expand()
    assert len(poses) == (9 - 1) * 4 == s.poses.count()
    assert all(math.hypot(x, z) > 0 for x, z, _ in poses)
    assert sorted({p[2] for p in poses}) == [-180.0, -90.0, 0.0, 90.0]
    r = {"random": {"count": 400, "radius_m": [3, 25], "seed": 7}}
    a, b = spec(poses=r).poses.expand(), spec(poses=r).poses.expand()
    assert a == b and len(a) == 400
    d = [math.hypot(x, z) for x, z, _ in a]
    assert min(d) >= 3.0 - 1e-3 and max(d) <= 25.0 + 1e-3
    # uniform by area: radii up to 14 m hold (14^2 - 3^2) / (25^2 - 3^2) of the points
    inner = sum(1 for v in d if v <= 14.0) / len(d)
    assert abs(inner - (14.0**2 - 9.0) / (625.0 - 9.0)) < 0.08
    assert all(-180.0 <= phi <= 180.0 for _, _, phi in a)
    assert a != spec(poses={"random": {**r["random"], "seed": 8}}).poses.expand()


@pytest.mark.parametrize("data,expected", [
    ({"name": "t"}, ["scale: required key is missing", "poses: required key is missing"]),
    ({**BASE, "scale": "huge"}, ["scale: input should be 'paper' or 'room'"]),
    ({**BASE, "noise_deg": [-1]}, ["noise_deg[0]: input should be greater than or equal to 0"]),
    ({**BASE, "outlier_ratio": [1.0]}, ["outlier_ratio[0]: input should be less than 1"]),
    ({**BASE, "landmarks": []}, ["landmarks: list should have at least 1 item"]),
    ({**BASE, "seeds": 0}, ["seeds: an integer N means the seeds 0..N-1"]),
    ({**BASE, "seeds": [1, 1]}, ["seeds: item 1 repeats item 0"]),
    ({**BASE, "seeds": "abc"}, ["seeds: give a list of seeds, an integer N or 'per_pose'"]),
    ({**BASE, "sucess": {}}, ["sucess: unknown key; did you mean 'success'?"]),
    ({**BASE, "poses": {"list": [[0, 0, 0]]}}, ["poses.list[0]: the start position coincides"]),
    ({**BASE, "poses": {"list": [[1, 2]]}}, ["poses.list[0][2]: value is missing"]),
    ({**BASE, "poses": {"list": [[1, 2, 3], [1, 2, 3]]}}, ["poses.list: item 1 repeats"]),
    ({**BASE, "poses": {}}, ["poses: give one of list, grid, random"]),
    ({**BASE, "poses": {"list": [[1, 2, 3]], "random": {"count": 1, "radius_m": [1, 2]}}},
     ["poses: give only one of list, grid, random, not list and random"]),
    ({**BASE, "poses": {"random": {"count": 5, "radius_m": [5, 1]}}},
     ["poses.random.radius_m: must be [inner, outer] m"]),
    ({**BASE, "poses": {"grid": {"x": [0, 0, 1], "z": [0, 0, 1], "phi_deg": [0, 0, 1]}}},
     ["poses: every grid point is the target"]),
    ({**BASE, "poses": {"grid": {"x": [1, 0, 3], "z": [0, 1, 2], "phi_deg": [0, 0, 1]}}},
     ["poses.grid.x: start (1) must be below stop (0)"]),
    ({**BASE, "poses": {"random": {"count": MAX_RUNS, "radius_m": [1, 2]}}, "seeds": 2},
     [f"seeds: the campaign has {2 * MAX_RUNS} runs; at most {MAX_RUNS}"]),
    ({**BASE, "controller": {"tau": -1}}, ["controller.tau: input should be greater than 0"]),
    ({**BASE, "controller": {"strategy": "paper"}},
     ["controller: strategy is set with the top-level key 'strategy'"]),
    ({**BASE, "estimation": {"threshold": 2}}, ["estimation.threshold: unknown key"]),
    ({**BASE, "transport": "hil", "scale": "paper"}, ["transport: hil runs at scale room"]),
    ({**BASE, "transport": "hil", "tensor": "metric"}, ["transport: hil estimates the tensor"]),
    ({**BASE, "transport": "hil", "phi1": "known"}, ["transport: hil: the controller cannot"]),
    ({**BASE, "hil": {"time_scale": 1000}}, ["hil.time_scale: input should be less than"]),
    ({**BASE, "transport": "hil", "hil": {"camera": "rendered", "time_scale": 3}},
     ["hil: camera: rendered runs at time_scale <= 2"]),
    ({**BASE, "timeout_s": float("nan")}, ["timeout_s: input should be"]),
    ({**BASE, "name": "a b"}, ["name: string should match pattern"]),
])
def test_bad_specs_name_the_key(data, expected):
    found = problems(data)
    for text in expected:
        assert any(p.startswith(text) for p in found), (text, found)


@pytest.mark.parametrize("content", [
    b"\xff\xfe\x00garbage", b"- just\n- a list\n", b"name: [unclosed\n", b"name: a\nname: b\n",
    b"", b"42\n", b"\x00\x01\x02",
])
def test_garbage_files_exit_2(tmp_path, capsys, content):
    path = tmp_path / "spec.yaml"
    path.write_bytes(content)
    assert main(["campaign", str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert str(path) in err and "problem" in err
    assert not (tmp_path / "out").exists()           # nothing was started or written


def test_bad_usage_exits_2(tmp_path, capsys):
    path = tmp_path / "spec.yaml"
    path.write_text(yaml.safe_dump(BASE))
    assert main(["campaign", str(tmp_path / "missing.yaml"), "--out", str(tmp_path / "o")]) == 2
    assert "cannot read the file" in capsys.readouterr().err
    assert main(["campaign", str(path), "--out", str(tmp_path / "o"), "--scheduler",
                 "tcp://127.0.0.1:1", "--workers", "2"]) == 2
    assert "--workers sizes the local cluster" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_info:
        main(["campaign", str(path), "--out", str(tmp_path / "o"), "--workers", "0"])
    assert exit_info.value.code == 2
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "notes.txt").write_text("mine")
    assert main(["campaign", str(path), "--out", str(busy)]) == 2
    assert "not a campaign directory" in capsys.readouterr().err
    assert (busy / "notes.txt").read_text() == "mine"
    (tmp_path / "file").write_text("x")
    assert main(["campaign", str(path), "--out", str(tmp_path / "file")]) == 2


def test_a_changed_spec_is_refused_unless_forced(tmp_path):
    d = CampaignDir(tmp_path / "c")
    d.prepare(spec())
    d.prepare(spec())                                   # the same spec: fine
    with pytest.raises(UsageError, match=r"changed: noise_deg, seeds"):
        d.prepare(spec(noise_deg=[0.5], seeds=2))
    d.prepare(spec(noise_deg=[0.5], seeds=2), force=True)
    d.prepare(spec(noise_deg=[0.5], seeds=2))
    (tmp_path / "c" / "campaign.json").write_text("{not json")
    with pytest.raises(UsageError, match="unreadable"):
        d.prepare(spec())


def test_bundled_campaigns_are_valid():
    names = bundled_campaigns()
    assert {"paper-catchment", "paper-catchment-100", "room-catchment", "paper-poses",
            "room-poses", "paper-grid", "ci-room", "ci-paper"} <= set(names)
    sizes = {n: len(expand(load_spec(n))) for n in names}
    assert sizes["paper-catchment"] == 1000 and sizes["room-catchment"] == 500
    assert sizes["paper-catchment-100"] == 100 and sizes["paper-grid"] == 640
    s = load_spec("paper-catchment")
    assert (s.scale, s.noise_deg, s.outlier_ratio, s.landmarks, s.rate_hz) == (
        "paper", [0.2], [0.2], [100], 20.0)
    assert s.poses.random.radius_m == (3.0, 25.0)


def test_hil_camera_reaches_the_scenario():
    from firmware_py.app.campaign.hil_run import scenario_data
    from hil_sim.scenario import validate_scenario

    for hil, camera in (({"camera": "rendered", "time_scale": 2}, "rendered"), ({}, "bearings")):
        s = spec(transport="hil", hil=hil)
        sc = validate_scenario(scenario_data(s.settings(), expand(s)[0].as_dict()))
        assert sc.camera == camera
    s = load_spec("rendered-hil")
    assert (s.transport, s.hil.camera, s.hil.link, len(expand(s))) == ("hil", "rendered", "can", 10)
    assert (s.success.position_m, s.success.heading_deg, s.hil.time_scale) == (0.02, 0.3, 2.0)
