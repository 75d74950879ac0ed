"""fastunc.sweep: units and their order, the serial engine, errors; under Ray (skipped when it is not
installed): two worker processes in parallel, a worker killed mid-unit retried and resumed, and the
paper tables of a tiny run on Ray, with a worker killed mid-finetuning, equal to the serial run's."""

import importlib.util
import json
import os
import signal
import time
from pathlib import Path

import pytest

from fastunc import sweep as sw
from fastunc.cli import main
from fastunc.stages import STAGES, PipelineConfig
from fastunc.sweep import run_units
from fastunc.units import MEMORY_GB, Unit, check_units
from test_pipeline import TINY

needs_ray = pytest.mark.skipif(not sw.ray_available(), reason="Ray is not installed (pip install 'fastunc[cluster]')")

_SPEC = importlib.util.spec_from_file_location("reproduce_tables",
                                               Path(__file__).resolve().parents[1] / "scripts" / "reproduce_tables.py")
rt = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(rt)

#: Summary keys that are wall times: they differ between any two runs, serial or not.
TIMING_KEYS = ("ransac_ms_mean", "query_ms_mean")


# units of module-level functions (Ray ships them to its workers by value: this module is not importable there)

def _add(a, inputs):
    return a + sum(v for v in inputs.values() if isinstance(v, int))  # (a _stamp input is a dict)


def _stamp(seconds, inputs):
    t0 = time.time()
    time.sleep(seconds)
    return {"pid": os.getpid(), "start": t0, "end": time.time()}


#: How long a unit waits for an event (another unit's marker file) before giving up: a guard against a
#: hang, never a measure of speed (the tests below order their units by events, not by the clock)
EVENT_WAIT_S = 300


def _await(folder, marker, inputs=None) -> bool:
    """Wait until ``folder/marker`` exists (True), or :data:`EVENT_WAIT_S` passed (False)."""
    t0 = time.monotonic()
    while not Path(folder, marker).exists():
        if time.monotonic() - t0 > EVENT_WAIT_S:
            return False
        time.sleep(0.02)
    return True


def _meet(folder, me, peer, inputs, then=None):
    """Mark ``me`` as running and wait for ``peer`` to run too; ``met``: they overlapped.  Each waits for
    the other's "seen" marker before ending, so neither ends before the other saw it; with ``then``,
    also for that marker.  ``me.done`` is written last: a unit that starts after this one finished sees it."""
    Path(folder, me).touch()
    met = _await(folder, peer)
    Path(folder, f"{me}.saw").touch()
    met = met and _await(folder, f"{peer}.saw") and (then is None or _await(folder, then))
    Path(folder, f"{me}.done").touch()
    return {"pid": os.getpid(), "met": met}


def _meet_then(folder, me, peer, then, inputs):
    return _meet(folder, me, peer, inputs, then=then)


def _hangs(folder, inputs):
    """Record its pid, then wait for a marker nobody writes; ``finished`` only if it was let run to the end."""
    Path(folder, "hangs.pid").write_text(str(os.getpid()))
    _await(folder, "never")
    Path(folder, "hangs.finished").touch()
    return {}


def _dies_once(flag, value, inputs):
    """SIGKILL this worker the first time (``flag`` records the dead worker's pid), then return ``value``."""
    if not os.path.exists(flag):
        Path(flag).write_text(str(os.getpid()))
        os.kill(os.getpid(), signal.SIGKILL)
    return value


def _dies_after_first_checkpoint(flag, fn, *args):
    """Wrap a unit: the first time, SIGKILL this worker right after its training wrote its first
    mid-run checkpoint (what a killed or OOM-killed worker leaves behind)."""
    import fastunc.scr_train as st

    *args, inputs = args
    if not os.path.exists(flag):
        real = st.save_checkpoint

        def save_then_die(path, payload):
            real(path, payload)
            if not payload.get("final"):
                Path(flag).write_text(str(os.getpid()))
                os.kill(os.getpid(), signal.SIGKILL)

        st.save_checkpoint = save_then_die
    return fn(*args, inputs)


def test_units_are_checked():
    with pytest.raises(ValueError, match="'a' is used twice"):
        check_units([Unit("a", _add, (1,)), Unit("a", _add, (1,))])
    with pytest.raises(ValueError, match=r"'b' depends on \['c'\]"):
        check_units([Unit("b", _add, (1,), deps=("c",)), Unit("c", _add, (1,))])
    with pytest.raises(ValueError, match="cpus"):
        check_units([Unit("a", _add, (1,), cpus=0)])
    with pytest.raises(ValueError, match="engine"):
        run_units([], engine="dask")
    with pytest.raises(ValueError, match="address: only with the Ray engine"):
        run_units([], engine="serial", address="127.0.0.1:6379")


def test_serial_engine_runs_in_list_order_with_the_dependencies_results():
    units = [Unit("a", _add, (1,)), Unit("b", _add, (10,), deps=("a",)), Unit("c", _add, (100,), deps=("a", "b"))]
    seen = []
    res = run_units(units, engine="serial", on_done=lambda u, r, info: seen.append((u.name, r, info["pid"])))
    assert res == {"a": 1, "b": 11, "c": 112}
    assert seen == [("a", 1, os.getpid()), ("b", 11, os.getpid()), ("c", 112, os.getpid())]


def test_without_ray_auto_is_serial_and_ray_is_refused(monkeypatch):
    monkeypatch.setattr(sw, "ray_available", lambda: False)
    assert run_units([Unit("a", _add, (1,))], engine="auto") == {"a": 1}
    with pytest.raises(ValueError, match=r"pip install 'fastunc\[cluster\]'"):
        run_units([Unit("a", _add, (1,))], engine="ray")
    with pytest.raises(ValueError, match="address: needs Ray"):
        run_units([Unit("a", _add, (1,))], engine="auto", address="auto")


@needs_ray
def test_auto_runs_serially_when_a_local_ray_does_not_start(monkeypatch):
    import ray

    if ray.is_initialized():
        pytest.skip("a Ray is already running in this process")
    tries = []

    def no_start(**kw):  # what ray.init raises when its processes come up too slowly
        tries.append(kw["tries"])
        raise Exception("The current node timed out during startup.")

    monkeypatch.setattr(sw, "start_ray", no_start)
    lines = []
    assert run_units([Unit("a", _add, (1,))], engine="auto", progress=lines.append) == {"a": 1}
    assert tries == [1] and "running serially" in lines[-1]
    with pytest.raises(Exception, match="timed out"):  # asked for Ray: no fallback, three tries
        run_units([Unit("a", _add, (1,))], engine="ray")
    assert tries == [1, sw._START_TRIES]


@pytest.fixture(scope="module")
def scene(pipe_scene):
    return pipe_scene  # conftest.py's


def test_pipeline_units_follow_the_stages_and_seed_every_stage(scene, tmp_path):
    base = PipelineConfig.from_dict(TINY)
    s = sw.Sweep(base, {"a": str(scene), "b": str(scene)}, 2, tmp_path / "sw")
    units = s.units()
    assert len(units) == 2 * 2 * (len(STAGES) + 1)
    by = {u.name: u for u in units}
    assert by["b/s1/select"].deps == ("b/s1/render", "b/s1/scr")
    assert by["a/s0/report"].deps == tuple(f"a/s0/{st}" for st in STAGES)
    assert by["a/s0/scr"].cpus == TINY["scr"]["threads"] and by["a/s0/fit"].memory_gb == MEMORY_GB["fit"]
    cfg = s.configs[("b", 1)]
    assert cfg.out == str(tmp_path / "sw" / "b" / "s1") and cfg.fit["seed"] == cfg.scr["seed"] == cfg.select["seed"] == 1
    assert cfg.fit["iters"] == TINY["fit"]["iters"]  # the base settings are kept under the seed
    assert (tmp_path / "sw" / "b" / "s1" / "pipeline.json").is_file()  # prepared for the workers
    md = sw.sweep_markdown({"scenes": {"a": {"0": [{"model": "E-SCRNet", "summary": {"acc_5cm_5deg": 10.0}}],
                                             "1": [{"model": "E-SCRNet", "summary": {"acc_5cm_5deg": 20.0}}]}}})
    assert "| a | E-SCRNet | 2 | 15.0 ± 5.0 | n/a |" in md


def test_sweep_cli_builds_scenes_x_seeds_and_writes_the_table(scene, tmp_path, monkeypatch, capsys):
    seen = {}

    def fake_run_units(units, on_done, **engine):  # every report "finishes" with a made-up result row
        seen["units"], seen["engine"] = units, engine
        for i, u in enumerate(u for u in units if u.name.endswith("/report")):
            on_done(u, {"results": [{"model": "E-SCRNet", "summary": {"acc_5cm_5deg": 10.0 * (i + 1)}}]},
                    {"seconds": 1.0, "pid": 1, "host": "h"})

    monkeypatch.setattr(sw, "run_units", fake_run_units)
    cfg = tmp_path / "tiny.json"
    cfg.write_text(json.dumps(TINY))
    out = tmp_path / "sw"
    assert main(["sweep", str(scene), "--seeds", "2", "--out", str(out), "--config", str(cfg), "-k", "2",
                 "--engine", "serial"]) == 0
    assert seen["engine"] == {"engine": "serial", "address": None, "cpus": None, "retries": 3}
    names = [u.name for u in seen["units"]]
    assert names[:2] == ["scene/s0/fit", "scene/s0/candidates"] and "scene/s1/report" in names
    cfg1 = seen["units"][names.index("scene/s1/fit")].args[0]
    assert (cfg1.k, cfg1.fit["seed"], cfg1.fit["iters"]) == (2, 1, TINY["fit"]["iters"])  # flag, seed, file
    assert "| scene | E-SCRNet | 2 | 15.0 ± 5.0 |" in capsys.readouterr().out
    assert json.loads((out / "sweep.json").read_text())["scenes"]["scene"]["s1"][0]["summary"]["acc_5cm_5deg"] == 20.0
    # a sweep killed while it rewrote its table left a temporary file: the next run removes it (and no other)
    stale, other = out / ".sweep.json.k1ll3d00.tmp", out / ".notes.txt.k1ll3d00.tmp"
    stale.write_bytes(b"partial")
    other.write_bytes(b"not ours")
    assert main(["sweep", str(scene), "--seeds", "2", "--out", str(out), "--config", str(cfg), "--engine", "serial"]) == 0
    assert not stale.exists() and other.is_file()


def test_sweep_cli_errors(scene, tmp_path, capsys):
    assert main(["sweep", "--out", str(tmp_path / "o")]) == 2
    assert "SCENE folders or --demo" in capsys.readouterr().err
    assert main(["sweep", str(tmp_path / "nope"), "--out", str(tmp_path / "o"), "--engine", "serial"]) == 2
    assert "nope: not a folder" in capsys.readouterr().err
    assert main(["sweep", str(scene), "--out", str(tmp_path / "o"), "--seeds", "0"]) == 2
    assert "--seeds" in capsys.readouterr().err
    assert main(["sweep", str(scene), "--out", str(tmp_path / "o"), "--engine", "serial", "--address", "x:1"]) == 2
    assert "--address" in capsys.readouterr().err


# ----------------------------------------------------------------------------------------------
# Ray: one local Ray of 2 CPUs for the module (its start is the slow part)


@pytest.fixture(scope="module")
def ray_local():
    import ray

    load, cores = os.getloadavg()[0], os.cpu_count()
    if load > 3 * cores:
        # Ray gives its own processes a fixed 30 s to come up; at this load (measured: 10-16 on 2 cores,
        # this run at nice 19) they take minutes and the start fails, whatever fastunc does
        pytest.skip(f"machine overloaded (load average {load:.1f} on {cores} cores): a local Ray cannot start")
    sw.start_ray(cpus=2, tries=2)
    yield ray
    ray.shutdown()


@needs_ray
def test_ray_runs_two_workers_at_once_and_retries_a_killed_one(ray_local, tmp_path):
    flag = tmp_path / "killed"
    units = [Unit("x", _meet, (str(tmp_path), "x", "y")), Unit("y", _meet, (str(tmp_path), "y", "x")),
             Unit("dies", _dies_once, (str(flag), 7)),
             Unit("after", _add, (1,), deps=("dies", "x"))]
    infos = {}
    res = run_units(units, engine="ray", on_done=lambda u, r, info: infos.setdefault(u.name, info))
    x, y = res["x"], res["y"]
    assert x["pid"] != y["pid"] and x["met"] and y["met"]  # in parallel
    assert x["pid"] != os.getpid()
    assert res["dies"] == 7 and res["after"] == 8
    assert infos["dies"]["pid"] != int(flag.read_text())  # ran again in another worker
    # a unit that fails on its own is not retried: its error comes back
    with pytest.raises(ZeroDivisionError):
        run_units([Unit("div", _div0)], engine="ray", retries=0)


def _div0(inputs):
    return 1 / 0


def _threads(inputs, folder=None):
    """Its thread counts; with ``folder``, the ``*.done`` markers there when it started."""
    import torch

    done = sorted(p.name for p in Path(folder).glob("*.done")) if folder else None
    return {"env": os.environ.get("FASTUNC_THREADS"), "torch": torch.get_num_threads(), "pid": os.getpid(),
            "done_before": done}


def _threads_in(folder, inputs):
    return _threads(inputs, folder)


def test_local_engine_runs_ready_units_side_by_side_on_their_share_of_the_cores(tmp_path):
    # x and y are ready together: one core each, at once, in two child processes; "after" waits for both
    # and, alone, gets both cores; the result of every unit reaches its dependants and on_done
    units = [Unit("x", _meet, (str(tmp_path), "x", "y"), cpus=2),
             Unit("y", _meet, (str(tmp_path), "y", "x"), cpus=2),
             Unit("after", _threads_in, (str(tmp_path),), deps=("x", "y"), cpus=2),
             Unit("sum", _add, (1,), deps=("after",))]
    infos = {}
    res = run_units(units, engine="local", cpus=2, on_done=lambda u, r, info: infos.setdefault(u.name, info))
    x, y = res["x"], res["y"]
    assert x["pid"] != y["pid"] and x["met"] and y["met"]  # in parallel
    assert os.getpid() not in {x["pid"], y["pid"], res["after"]["pid"]}
    assert infos["x"]["cpus"] == infos["y"]["cpus"] == 1 and infos["after"]["cpus"] == 2
    assert res["after"]["env"] == "2" and res["after"]["torch"] == 2
    assert res["after"]["done_before"] == ["x.done", "y.done"]  # it waited for both
    assert res["sum"] == 1
    # a unit's own error comes back at once: the unit running beside it (waiting for an event that never
    # comes) is stopped, not awaited
    hang = tmp_path / "hang"
    hang.mkdir()
    with pytest.raises(ZeroDivisionError):
        run_units([Unit("long", _hangs, (str(hang),)), Unit("div", _div0)], engine="local", cpus=2)
    assert not (hang / "hangs.finished").exists()
    if (hang / "hangs.pid").exists():  # it had started: its process is gone
        with pytest.raises(ProcessLookupError):
            os.kill(int((hang / "hangs.pid").read_text()), 0)
    # a unit asking for fewer cores than are free keeps its count
    assert run_units([Unit("one", _threads, cpus=1)], engine="local", cpus=2)["one"]["torch"] == 1
    with pytest.raises(ValueError, match="address"):
        run_units([Unit("one", _threads)], engine="local", address="auto")


def _grower(folder, inputs):
    """A growing unit: follow the engine's grant (as a training loop does per step) until torch's thread
    count has been 1 and then 3; returns the counts seen in order (repeats dropped), and marks each new
    count ``grower-N`` in ``folder`` (the other units wait for those events)."""
    from fastunc.threads import follow_grant

    seen, t0 = [], time.monotonic()
    while time.monotonic() - t0 < EVENT_WAIT_S:  # a hang guard
        n = follow_grant()
        if not seen or seen[-1] != n:
            seen.append(n)
            Path(folder, f"grower-{n}").touch()
        if 1 in seen and seen[-1] == 3:
            break
        time.sleep(0.02)
    return seen


def test_local_engine_lends_idle_cores_to_growing_units_and_takes_them_back(tmp_path):
    # 3 cores: the grower starts beside "a" with 1 core and is lent the idle third at once (2); when
    # "a" ends, "b" and "c" become ready together and find one free core: one core lent to the grower
    # comes back (1) so that both start; when they end it is lent all three (its cpus)
    # ordered by events, not by the clock: "a" runs until the grower has seen 2, "b" and "c" until it has
    # seen 1, however slowly a loaded host starts and schedules the children
    d = str(tmp_path)
    units = [Unit("grower", _grower, (d,), cpus=3, grows=True), Unit("a", _await, (d, "grower-2")),
             Unit("b", _meet_then, (d, "b", "c", "grower-1"), deps=("a",)),
             Unit("c", _meet_then, (d, "c", "b", "grower-1"), deps=("a",))]
    infos = {}
    res = run_units(units, engine="local", cpus=3, on_done=lambda u, r, info: infos.setdefault(u.name, info))
    seen = res["grower"]  # b and c may end one after the other: 2, 1, (2,) 3
    assert seen[:2] == [2, 1] and seen[-1] == 3 and seen[1:] == sorted(seen[1:]), seen
    assert infos["grower"]["cpus"] == 1 and infos["grower"]["cpus_peak"] == 3
    # both ran at once (no core waited for the grower): each saw the other running, however slowly
    # its spawned child started
    assert res["b"]["met"] and res["c"]["met"]
    # a unit that does not grow keeps the count it started with, however many cores fall idle
    res = run_units([Unit("fixed", _threads, cpus=2), Unit("short", _stamp, (0.1,))], engine="local", cpus=2)
    assert res["fixed"]["torch"] == 1


def _grower_once(folder, inputs):
    """A growing unit's step: follow the grant once and report the counts (fixed mode binds no grant)."""
    from fastunc.threads import follow_grant

    return {**_threads(inputs, folder), "followed": follow_grant()}


def test_local_engine_fixed_threads_runs_each_unit_on_its_own_count(tmp_path):
    # fixed_threads: "a" and "b" (1 core each) run side by side; "big" (2 cores, growing) is ready at
    # once too but waits until both cores are free, then runs on exactly 2; "tail" asks for 1 and gets 1
    # although both cores are idle then, and nothing is ever lent (the counts never follow the timing)
    d = str(tmp_path)
    units = [Unit("a", _meet, (d, "a", "b"), cpus=1), Unit("b", _meet, (d, "b", "a"), cpus=1),
             Unit("big", _grower_once, (d,), cpus=2, grows=True),
             Unit("tail", _threads_in, (d,), deps=("big",), cpus=1, grows=True)]
    infos = {}
    res = run_units(units, engine="local", cpus=2, fixed_threads=True,
                    on_done=lambda u, r, info: infos.setdefault(u.name, info))
    assert res["a"]["met"] and res["b"]["met"]
    assert res["big"]["done_before"] == ["a.done", "b.done"]  # it waited for both cores
    assert res["big"]["torch"] == res["big"]["followed"] == 2 and res["big"]["env"] == "2"
    assert res["tail"]["torch"] == 1
    assert {u: (i["cpus"], i["cpus_peak"]) for u, i in infos.items()} == {u: (n, n) for u, n in
                                                                          (("a", 1), ("b", 1), ("big", 2), ("tail", 1))}
    # a unit asking for more cores than there are runs on all of them
    assert run_units([Unit("wide", _threads, cpus=4)], engine="local", cpus=2, fixed_threads=True)["wide"]["torch"] == 2
    with pytest.raises(ValueError, match="fixed_threads"):
        run_units([Unit("one", _threads)], engine="serial", fixed_threads=True)


def _logs(inputs):
    import logging

    logging.getLogger("fastunc.test_child").info("hello from a child of the local engine")
    return os.getpid()


def test_local_engine_children_log_as_the_parent_does(capfd):
    # `fastunc -v pipeline` configures INFO logging in the parent: the stages' INFO lines, logged in the
    # children, must reach the terminal too; without -v (WARNING) they stay quiet
    import logging

    root = logging.getLogger()
    handler = logging.StreamHandler()
    handler.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
    level = root.level
    root.addHandler(handler)
    try:
        for lvl, shown in ((logging.INFO, True), (logging.WARNING, False)):
            root.setLevel(lvl)
            pid = run_units([Unit("log", _logs)], engine="local", cpus=1)["log"]
            err = capfd.readouterr().err
            assert pid != os.getpid()
            assert ("hello from a child of the local engine" in err) is shown, err
    finally:
        root.removeHandler(handler)
        root.setLevel(level)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return Path(f"/proc/{pid}/status").is_file() and "zombie" not in Path(f"/proc/{pid}/status").read_text()


def test_local_engine_workers_end_when_the_parent_is_killed(tmp_path):
    """A pipeline killed with SIGKILL must not leave its stage worker training on (re-parented): the
    worker's watchdog ends it within seconds."""
    import subprocess
    import sys

    pid_file = tmp_path / "worker.pid"
    code = ("import functools, sys; sys.path.insert(0, sys.argv[1]); from test_sweep import _unit_sleep; "
            "from fastunc.sweep import run_units; from fastunc.units import Unit; "
            "run_units([Unit('w', functools.partial(_unit_sleep, sys.argv[2]))], engine='local', cpus=1)")
    parent = subprocess.Popen([sys.executable, "-c", code, str(Path(__file__).parent), str(pid_file)])
    try:
        for _ in range(600):
            if pid_file.is_file() and pid_file.read_text():
                break
            time.sleep(0.1)
        worker = int(pid_file.read_text())
        assert _alive(worker)
        parent.kill()
        parent.wait()
        for _ in range(100):
            if not _alive(worker):
                break
            time.sleep(0.1)
        assert not _alive(worker), "the worker outlived its killed parent"
    finally:
        parent.kill()
        if pid_file.is_file() and pid_file.read_text() and _alive(int(pid_file.read_text())):
            os.kill(int(pid_file.read_text()), signal.SIGKILL)


def _unit_sleep(path, inputs):
    """A unit that says where it runs, then outlives any test (unless its watchdog ends it)."""
    Path(path).write_text(str(os.getpid()))
    time.sleep(120)


def _tables(out: Path) -> tuple[dict, str]:
    """tables.json's rows and info without the wall times, and the tables rendered from them."""
    res = json.loads((out / "tables.json").read_text())
    rows = {name: [{k: v for k, v in s.items() if k not in TIMING_KEYS} for s in per] for name, per in res["rows"].items()}
    return {"rows": rows, "info": res["info"]}, rt.tables_markdown({"scene": res["scene"], "rows": rows,
                                                                    "info": res["info"]})


@needs_ray
def test_tables_on_ray_with_a_killed_worker_equal_the_serial_tables(ray_local, scene, tmp_path):
    # finetuning checkpoints every 5 of its 20 steps, so a worker can die in the middle of it
    extra = {**TINY, "finetune": {"max_color_var": 10.0, "max_depth_var": 10.0, "min_opacity": 0.0, "ckpt_every": 5}}

    def reproduction(out):
        cfg = PipelineConfig(scene=str(scene), out=str(out / "pipeline")).merged(rt.SCENE_SETTINGS).merged(extra)
        out.mkdir()
        return rt.Reproduction(cfg.validate(), out, seeds=1)

    serial = reproduction(tmp_path / "serial")
    serial.run(engine="serial")

    on_ray = reproduction(tmp_path / "ray")
    flag = tmp_path / "killed"
    units = [Unit(u.name, _dies_after_first_checkpoint, (str(flag), u.fn, *u.args), u.deps, u.cpus, u.memory_gb)
             if u.name == "finetune" else u for u in on_ray.units()]
    infos = {}

    def on_done(u, r, info):
        infos[u.name] = info
        on_ray.on_done(u, r, info)

    run_units(units, engine="ray", on_done=on_done)
    assert flag.is_file(), "the worker was not killed"
    assert infos["finetune"]["pid"] != int(flag.read_text())
    marker = json.loads((tmp_path / "ray" / "pipeline" / "stages" / "finetune.json").read_text())
    assert marker["resumed"] is True  # the retry continued from the dead worker's checkpoint
    assert len({i["pid"] for i in infos.values()}) >= 2  # the work was spread over the workers
    assert os.getpid() not in {i["pid"] for i in infos.values()}

    s, s_md = _tables(tmp_path / "serial")
    r, r_md = _tables(tmp_path / "ray")
    assert set(s["rows"]) == {"escrnet", "escrnet_all", "escrnet_uncertain", "high", "control", "low", "random",
                              "noprune", "scrnet", "scrnet_all"}
    assert json.dumps(r, sort_keys=True) == json.dumps(s, sort_keys=True)
    assert r_md == s_md and "(not run)" not in r_md
