"""Outputs the OS refuses (a file in the way, an unwritable folder, a full disk): one line naming the path
and the cause, exit status 1, no temporary file left, and once the cause is gone `--resume` finishes
bit-identical to a run that never failed (deterministic mode: tests/conftest.py)."""

import errno
import json
import os
import pickle

import pytest
import torch

import fastunc.io
from fastunc.cli import main
from fastunc.demo_scene import make_demo_scene
from fastunc.io import OutputError, atomic_write_text

TINY = {"batch_rays": 512, "grid_resolution": 32, "ckpt_every": 10, "log_every": 10, "pose_warmup": 5,
        "field": {"n_levels": 4, "log2_table_size": 12, "base_resolution": 8, "finest_resolution": 64, "hidden": 16,
                  "color_hidden": 16},
        "march": {"step": 0.04, "guide_step": 0.02, "max_samples": 64}}


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return make_demo_scene(tmp_path_factory.mktemp("scene") / "demo", width=24, height=18, n_train=6, n_test=2,
                           supersample=1)


@pytest.fixture(scope="module")
def config(tmp_path_factory):
    p = tmp_path_factory.mktemp("cfg") / "tiny.json"
    p.write_text(json.dumps(TINY))
    return p


def fit_cli(scene, config, out, *extra):
    return main(["fit", str(scene), "--config", str(config), "--out", str(out), "--iters", "20", *extra])


@pytest.fixture(scope="module")
def straight(scene, config, tmp_path_factory):
    """A run that never failed: its checkpoint."""
    out = tmp_path_factory.mktemp("straight") / "run"
    assert fit_cli(scene, config, out) == 0
    return torch.load(out / "checkpoint.pt", weights_only=False)


def one_error_line(capsys, path_part: str, cause: str) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = [ln for ln in err.splitlines() if "error" in ln]  # the rest: the progress bar's lines
    assert len(lines) == 1, err
    line = lines[0]
    assert line.startswith("fastunc: error: cannot write ") and path_part in line and cause in line, line
    assert "then run the command again" in line
    return line


def no_temp_files(folder) -> bool:
    return not [p for p in folder.rglob("*") if p.name.endswith(".tmp")]


def same_as(straight, out) -> None:
    ck = torch.load(out / "checkpoint.pt", weights_only=False)
    assert ck["iteration"] == straight["iteration"] == 20
    for grp in ("model", "appearance", "poses", "optimizer"):
        a, b = straight[grp], ck[grp]
        if grp == "optimizer":
            a, b = [s for st in a["state"].values() for s in st.values()], [s for st in b["state"].values() for s in st.values()]
            assert all(torch.equal(x, y) for x, y in zip(a, b))
            continue
        for k in a:
            assert torch.equal(a[k], b[k]), (grp, k)


def test_a_file_in_the_output_path_is_one_line_and_the_run_then_finishes(scene, config, straight, tmp_path, capsys):
    (tmp_path / "runs").write_text("a file where the output folder belongs")
    out = tmp_path / "runs" / "fit"
    assert fit_cli(scene, config, out) == 1
    one_error_line(capsys, str(out), f"{tmp_path / 'runs'} is a file, not a folder")
    (tmp_path / "runs").unlink()
    assert fit_cli(scene, config, out) == 0
    same_as(straight, out)


def _refuse(monkeypatch, under, err_no, when=lambda name: True):
    """Make creating files below ``under`` fail with ``err_no`` (as an unwritable or read-only folder does)
    for temporary files whose target name passes ``when``."""
    real = fastunc.io.tempfile.mkstemp

    def mkstemp(*a, prefix="", dir=None, **k):
        if dir is not None and str(dir).startswith(str(under)) and when(prefix):
            raise OSError(err_no, os.strerror(err_no), os.path.join(str(dir), prefix + "XXXX.tmp"))
        return real(*a, prefix=prefix, dir=dir, **k)

    monkeypatch.setattr(fastunc.io.tempfile, "mkstemp", mkstemp)


@pytest.mark.parametrize("err_no", [errno.EACCES, errno.EROFS])
def test_an_unwritable_output_folder_is_one_line_and_the_run_then_finishes(scene, config, straight, tmp_path,
                                                                          capsys, monkeypatch, err_no):
    out = tmp_path / "fit"
    out.mkdir()
    if err_no == errno.EACCES and os.geteuid() != 0:  # a real read-only folder (root writes through chmod)
        out.chmod(0o500)
        undo = lambda: out.chmod(0o700)  # noqa: E731
    else:
        with monkeypatch.context() as m:
            _refuse(m, out, err_no)
            assert fit_cli(scene, config, out) == 1
        undo = None
    if undo is not None:
        assert fit_cli(scene, config, out) == 1
        undo()
    cause = "permission denied" if err_no == errno.EACCES else "read-only file system"
    one_error_line(capsys, str(out / "config.json"), cause)
    assert list(out.iterdir()) == []  # nothing half-written
    assert fit_cli(scene, config, out) == 0
    same_as(straight, out)


@pytest.mark.parametrize("failing", [2, 1])
def test_a_full_disk_at_a_checkpoint_keeps_the_last_one_and_resume_finishes(scene, config, straight, tmp_path,
                                                                            capsys, monkeypatch, failing):
    # the disk fills while the second checkpoint (step 20) is being written: the data went into the temporary
    # file, fsync fails with ENOSPC (as on a full tmpfs); the step-10 checkpoint stays, the temporary goes.
    # failing = 1: the disk is full at the first checkpoint: there is none, and --resume (as the message says)
    # starts the run over (measured on a real 600 kB tmpfs too: docs/BENCHMARKS.md)
    out = tmp_path / "fit"
    real_mkstemp, real_fsync = fastunc.io.tempfile.mkstemp, fastunc.io.os.fsync
    ckpt_fds, writes = set(), []

    def mkstemp(*a, prefix="", **k):
        fd, name = real_mkstemp(*a, prefix=prefix, **k)
        if prefix.startswith(".checkpoint.pt."):
            writes.append(name)
            if len(writes) == failing:
                ckpt_fds.add(fd)
        return fd, name

    def fsync(fd):
        if fd in ckpt_fds:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real_fsync(fd)

    with monkeypatch.context() as m:
        m.setattr(fastunc.io.tempfile, "mkstemp", mkstemp)
        m.setattr(fastunc.io.os, "fsync", fsync)
        assert fit_cli(scene, config, out) == 1
    one_error_line(capsys, str(out / "checkpoint.pt"), "no space left on device")
    assert len(writes) == failing and not os.path.exists(writes[-1]) and no_temp_files(out)
    if failing == 2:
        assert torch.load(out / "checkpoint.pt", weights_only=False)["iteration"] == 10  # the last good one
    else:
        assert not (out / "checkpoint.pt").exists() and (out / "config.json").is_file()
    assert fit_cli(scene, config, out, "--resume") == 0
    same_as(straight, out)


def test_output_error_names_the_path_survives_pickling_and_cleans_up(tmp_path, monkeypatch):
    (tmp_path / "f").write_text("x")
    with pytest.raises(OutputError) as e:
        atomic_write_text(tmp_path / "f" / "sub" / "a.txt", "hello")
    assert str(e.value).startswith(f"cannot write {tmp_path / 'f' / 'sub' / 'a.txt'}: {tmp_path / 'f'} is a file")
    again = pickle.loads(pickle.dumps(e.value))  # the sweep's local engine sends it between processes
    assert isinstance(again, OutputError) and str(again) == str(e.value) and again.errno == e.value.errno
    real_replace = fastunc.io.os.replace

    def vanish(src, dst):  # the folder is removed between the write and the rename
        for p in tmp_path.joinpath("d").iterdir():
            p.unlink()
        tmp_path.joinpath("d").rmdir()
        return real_replace(src, dst)

    monkeypatch.setattr(fastunc.io.os, "replace", vanish)
    with pytest.raises(OutputError, match=r"cannot write .*a\.txt: its folder .*d is gone"):
        atomic_write_text(tmp_path / "d" / "a.txt", "hello")
    # ENOENT in a folder that is there but creates nothing (procfs, some mounts): not called gone
    from fastunc.io import describe_os_error

    msg = describe_os_error(OSError(errno.ENOENT, "No such file or directory", str(tmp_path / "x.ply")))
    assert "takes no new files (no such file or directory)" in msg and "gone" not in msg


def test_an_os_error_outside_fastunc_io_is_one_line_too(tmp_path, capsys, monkeypatch):
    # a write that does not go through fastunc.io (a library's own file, a folder made by hand) reaches the
    # CLI's entry as a bare OSError: the same one line, exit 1
    import fastunc.fit

    (tmp_path / "f").write_text("x")

    def raw(cfg, resume=False):
        raise NotADirectoryError(errno.ENOTDIR, os.strerror(errno.ENOTDIR), str(tmp_path / "f" / "run"))

    monkeypatch.setattr(fastunc.fit, "fit", raw)
    assert main(["fit", "--out", str(tmp_path / "f" / "run")]) == 1
    one_error_line(capsys, str(tmp_path / "f" / "run"), f"{tmp_path / 'f'} is a file, not a folder")
    monkeypatch.setattr(fastunc.fit, "fit", lambda cfg, resume=False: (_ for _ in ()).throw(OSError("no errno")))
    assert main(["fit"]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("fastunc: error: no errno; fix the cause") and "\n" not in err
