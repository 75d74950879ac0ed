"""Suite-wide settings and shared data.

Every stage runs in deterministic mode (fastunc.determinism), so that straight runs, repeats and resumes
compare bit for bit on any host load and thread count.  The pipeline tests share one tiny demo scene and
one straight serial pipeline run of ``test_pipeline.TINY`` on it (the slowest thing the suite makes once)."""

import os

import pytest

os.environ.setdefault("FASTUNC_DETERMINISTIC", "1")


@pytest.fixture(scope="session")
def pipe_scene(tmp_path_factory):
    """The demo scene at 64x48: 12 training frames, 3 test queries; tests read it, never write it."""
    from fastunc.demo_scene import make_demo_scene

    return make_demo_scene(tmp_path_factory.mktemp("pipe") / "scene", width=64, height=48, n_train=12, n_test=3,
                           supersample=1)


@pytest.fixture(scope="session")
def pipe_run(pipe_scene, tmp_path_factory):
    """``RUN``: one straight serial ``run_pipeline`` of ``test_pipeline.TINY`` on :func:`pipe_scene`.

    Tests read it (the reference a local-engine run must repeat bit for bit; the viewer's input); the
    viewer's training-view cache in ``RUN/fit`` is the only thing a test adds."""
    from fastunc.pipeline import run_pipeline
    from fastunc.stages import PipelineConfig
    from test_pipeline import TINY

    out = tmp_path_factory.mktemp("piperun") / "run"
    run_pipeline(PipelineConfig.from_dict({**TINY, "scene": str(pipe_scene), "out": str(out)}), progress=lambda s: None)
    return out
