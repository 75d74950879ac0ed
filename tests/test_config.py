"""Typed configs (fastunc.config): every field of every stage config refuses a value of the wrong type
with one line naming the file, the table and the key; the CLI prints it as one line, no traceback."""

import dataclasses
import re
import subprocess
import sys
import typing

import pytest

from fastunc.bench import KernelBenchConfig
from fastunc.candidates import CandidateConfig
from fastunc.config import check_fields, check_value
from fastunc.demo_scene import DemoSceneConfig
from fastunc.fit import FitConfig
from fastunc.localizer import LocalizeConfig
from fastunc.nerf_eval import EvalConfig
from fastunc.stages import SECTIONS, PipelineConfig, table_classes
from fastunc.render_views import RenderConfig
from fastunc.scene_view import CloudConfig
from fastunc.scr_net import NetConfig
from fastunc.scr_predict import PredictConfig
from fastunc.scr_train import TrainConfig
from fastunc.select import SelectConfig
from fastunc.unerf import FieldConfig, MarchConfig

CONFIGS = [FitConfig, FieldConfig, MarchConfig, TrainConfig, PredictConfig, NetConfig, CandidateConfig, RenderConfig,
           SelectConfig, LocalizeConfig, PipelineConfig, EvalConfig, CloudConfig, KernelBenchConfig, DemoSceneConfig]


def _is_str(tp) -> bool:
    """Whether a string is a valid value of the annotation (str, Literal of strings, str | None)."""
    if tp is str:
        return True
    args = typing.get_args(tp)
    if typing.get_origin(tp) is typing.Literal:
        return any(isinstance(a, str) for a in args)
    return any(_is_str(a) for a in args) if args else False


def wrong_values(tp):
    """Values of the wrong type for an annotation: a nested list fits no config field's type, and a string
    fits none but the text fields (which get a number instead)."""
    return [[["x"]], 3 if _is_str(tp) else "many"]


def test_every_field_of_every_config_refuses_a_wrong_type_naming_the_key():
    n = 0
    for cls in CONFIGS:
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            for bad in wrong_values(hints[f.name]):
                with pytest.raises(ValueError) as e:
                    check_fields(cls, {f.name: bad}, "run.toml")
                msg = str(e.value)  # a list's element is named by its index: "extra[0]"
                assert re.match(rf"run\.toml: {f.name}(\[0\])?: expected .+, got \S", msg), (cls.__name__, msg)
                assert "\n" not in msg
                n += 1
    assert n > 2 * 200  # every field of the 15 configs, twice


def test_every_field_of_every_pipeline_table_is_checked_when_the_file_is_read():
    # the real path of `fastunc pipeline --config run.toml` and `fastunc sweep --config`: the tables are
    # checked against their stages' configs before any stage runs, nested tables (fit.march) included
    assert set(table_classes()) == set(SECTIONS)
    for section, cls in table_classes().items():
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            for bad in wrong_values(hints[f.name]):
                with pytest.raises(ValueError, match=rf"^run\.toml: \[{section}\] {f.name}(\[0\])?: expected "):
                    PipelineConfig.from_dict({section: {f.name: bad}}, where="run.toml")
    for sub, cls in (("field", FieldConfig), ("march", MarchConfig)):
        for f in dataclasses.fields(cls):
            bad = wrong_values(typing.get_type_hints(cls)[f.name])[1]
            with pytest.raises(ValueError, match=rf"^run\.toml: \[fit\] {sub}\.{f.name}: expected "):
                PipelineConfig.from_dict({"fit": {sub: {f.name: bad}}}, where="run.toml")
            with pytest.raises(ValueError, match=rf"^fit\.json: {sub}\.{f.name}: expected "):
                FitConfig.from_dict({sub: {f.name: bad}}, where="fit.json")


def test_values_of_the_right_type_are_taken_and_converted():
    kw = check_fields(FitConfig, {"iters": 3.0, "lr": 1, "pose_refine": False, "march": {"step": 1}}, "f")
    assert kw["iters"] == 3 and type(kw["iters"]) is int and type(kw["lr"]) is float
    assert isinstance(kw["march"], MarchConfig) and kw["march"].step == 1.0
    kw = check_fields(RenderConfig, {"depth_range": [0, 4.5], "march": None}, "f")
    assert kw["depth_range"] == (0.0, 4.5) and kw["march"] is None
    assert check_fields(TrainConfig, {"extra": ("a.json",)}, "f")["extra"] == ["a.json"]
    assert check_value(typing.Literal["a", "b"], "b", "f", "k") == "b"
    for bad, expected in ((2.5, "an integer"), (True, "an integer")):  # a bool is not a count
        with pytest.raises(ValueError, match=f"f: iters: expected {expected}, got {bad!r}"):
            check_fields(FitConfig, {"iters": bad}, "f")
    with pytest.raises(ValueError, match="expected one of 'a', 'b', got 'c'"):
        check_value(typing.Literal["a", "b"], "c", "f", "k")
    with pytest.raises(ValueError, match=r"f: depth_range: expected a list of 2"):
        check_fields(RenderConfig, {"depth_range": [1.0]}, "f")
    with pytest.raises(ValueError, match=r"f: unknown option 'itres'"):
        check_fields(FitConfig, {"itres": 1}, "f")
    with pytest.raises(ValueError, match=r"f: \[fit\] fit: expected a table of FitConfig options, got 3"):
        check_fields(FitConfig, 3, "f", "[fit] fit")


@pytest.mark.parametrize("command,text", [
    (["fit"], 'iters = "many"\n'),
    (["pipeline", "SCENE"], '[fit]\niters = "many"\n'),
    (["sweep", "SCENE", "--engine", "serial"], '[fit]\niters = "many"\n'),
])
def test_cli_prints_one_line_naming_file_table_and_key(tmp_path, command, text):
    cfg = tmp_path / "run.toml"
    cfg.write_text(text)
    args = [a.replace("SCENE", str(tmp_path)) for a in command]
    r = subprocess.run([sys.executable, "-m", "fastunc.cli", *args, "--config", str(cfg), "--out", str(tmp_path / "o")],
                       capture_output=True, text=True)
    assert r.returncode == 2, r.stderr
    table = "" if command[0] == "fit" else "[fit] "
    assert r.stderr.strip() == f"fastunc: error: {cfg}: {table}iters: expected an integer, got 'many'"
    assert not (tmp_path / "o").exists()
