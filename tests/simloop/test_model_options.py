"""``--model`` and ``--init-from`` as a user runs them, on the test-only fake source."""

import json
import os
from pathlib import Path

import pytest
import torch

from dgsm.online import OnlineLearner
from dgsm.trainer import ContinualRunner
from scenarios import spec as spec_module
from simloop.cli import main
from tests.simloop.test_loop import FAST

FAST_RUN = [*FAST, "--rerun", "off"]
NO_STEPS = ["--train-every", "100000"]
"""Later --train-every wins: the learner takes no optimiser step in a 15 s scenario."""
TINY_TRAIN = [
    "--strategy",
    "vanilla",
    "--epochs",
    "1",
    "--samples",
    "40",
    "--batch-size",
    "16",
    "--mdn-epochs",
    "1",
    "--quiet",
]
COMMANDS = ("train", "experiment", "run", "demo", "stress")


def _use_fake_source(monkeypatch, cache: Path) -> None:
    monkeypatch.setitem(spec_module.SOURCES, "fake", "tests.scenarios.fake_source")
    monkeypatch.setenv("SIMLOOP_CACHE", str(cache))


@pytest.fixture(autouse=True)
def fake(monkeypatch, tmp_path):
    _use_fake_source(monkeypatch, tmp_path / "cache")


def run(out: Path, *extra: str, stream: str = "fake:weave") -> int:
    return main(["run", "--stream", stream, "--out", str(out), *FAST_RUN, *extra])


def train(out: Path, *extra: str, stream: str = "fake:lanes") -> int:
    return main(["train", "--stream", stream, "--out", str(out), *TINY_TRAIN, *extra])


def weights(path: Path) -> dict[str, torch.Tensor]:
    return torch.load(path, map_location="cpu", weights_only=False)["model"]


def assert_same_weights(got: dict, want: dict) -> None:
    assert set(got) == set(want)
    for key in want:
        assert torch.equal(got[key], want[key]), key


@pytest.fixture(scope="module")
def sources(tmp_path_factory):
    """Checkpoints of earlier commands, made once: a trained `run` (cv-residual), a `train` of
    each variant, and a cv-residual `train` of other observed/future frames."""
    root = tmp_path_factory.mktemp("sources")
    with pytest.MonkeyPatch.context() as monkeypatch:
        _use_fake_source(monkeypatch, root / "cache")
        assert run(root / "run") == 0
        assert train(root / "paper") == 0
        assert train(root / "cv", "--model", "cv-residual") == 0
        assert train(root / "short", "--model", "cv-residual", "--obs-frames", "10",
                     "--fut-frames", "20") == 0  # fmt: skip
    made = {name: root / name / "checkpoint.pt" for name in ("run", "paper", "cv", "short")}
    run_metrics = json.loads((root / "run" / "metrics.json").read_text())
    assert run_metrics["train_steps"] > 5, "the source run must move its weights off the init"
    return made


def first_weights_of_runs(monkeypatch) -> list[dict]:
    """Spy: the model weights of every online learner right after it is built."""
    seen = []
    original = OnlineLearner.__init__

    def spy(self, *args, **kwargs):
        original(self, *args, **kwargs)
        seen.append(self.predictor.state_dict())

    monkeypatch.setattr(OnlineLearner, "__init__", spy)
    return seen


def first_weights_of_training(monkeypatch) -> list[dict]:
    """Spy: the model weights when the offline runner starts its first scenario."""
    seen = []
    original = ContinualRunner._scenario

    def spy(self, c, predictor, repository, state):
        if c == 0:
            seen.append(predictor.state_dict())
        return original(self, c, predictor, repository, state)

    monkeypatch.setattr(ContinualRunner, "_scenario", spy)
    return seen


# 1. the variant reaches the learner


def test_run_model_variant_reaches_the_learner(tmp_path):
    """Untrained, cv-residual predicts exactly constant velocity; the paper's model does not."""
    assert run(tmp_path / "default", *NO_STEPS) == 0
    assert run(tmp_path / "paper", *NO_STEPS, "--model", "paper") == 0
    default, paper = (
        json.loads((tmp_path / name / "metrics.json").read_text()) for name in ("default", "paper")
    )
    assert default["config"]["train"]["model"] == "cv-residual"
    assert paper["config"]["train"]["model"] == "paper"
    for metrics in (default, paper):
        assert metrics["train_steps"] == 0
    cv, pp = default["online"]["fake:weave"], paper["online"]["fake:weave"]
    assert cv["scored_agents"] == pp["scored_agents"] > 0
    assert cv["cv_ade"] == pp["cv_ade"] > 0.1
    assert cv["ade"] == pytest.approx(cv["cv_ade"], abs=1e-3)
    assert cv["fde"] == pytest.approx(cv["cv_fde"], abs=1e-3)
    assert abs(pp["ade"] - pp["cv_ade"]) > 0.5
    heldout = default["forgetting_curve"][-1]
    assert heldout["ade"]["fake:weave"] == pytest.approx(heldout["cv_ade"]["fake:weave"], abs=1e-3)
    variants = {
        name: torch.load(tmp_path / name / "checkpoint.pt", weights_only=False)["variant"]
        for name in ("default", "paper")
    }
    assert variants == {"default": "cv-residual", "paper": "paper"}


def test_train_model_variant_reaches_the_learner(sources):
    """`train` defaults to the paper's model; --model cv-residual trains the residual head."""
    for name, variant in (("paper", "paper"), ("cv", "cv-residual")):
        out = sources[name].parent
        assert json.loads((out / "metrics.json").read_text())["config"]["model"] == variant
        state = torch.load(sources[name], weights_only=False)
        assert state["results"]["config"]["model"] == variant
        has_head = any(key.startswith("head.") for key in state["model"])
        assert has_head == (variant == "cv-residual")


# 2. --init-from loads the weights


def test_run_starts_from_a_run_checkpoint(tmp_path, monkeypatch, sources):
    seen = first_weights_of_runs(monkeypatch)
    out = tmp_path / "from_run"
    assert run(out, *NO_STEPS, "--init-from", str(sources["run"])) == 0
    assert len(seen) == 1
    assert_same_weights(seen[0], weights(sources["run"]))
    assert_same_weights(weights(out / "checkpoint.pt"), weights(sources["run"]))
    config = json.loads((out / "metrics.json").read_text())["config"]["train"]
    assert config["init_from"] == str(sources["run"])
    # without --init-from the same run starts elsewhere: the source's weights were trained
    assert run(tmp_path / "fresh", *NO_STEPS) == 0
    fresh = weights(tmp_path / "fresh" / "checkpoint.pt")
    assert any(not torch.equal(fresh[k], v) for k, v in weights(sources["run"]).items())


@pytest.mark.parametrize(("source", "model"), [("cv", "cv-residual"), ("paper", "paper")])
def test_run_starts_from_a_train_checkpoint(tmp_path, monkeypatch, sources, source, model):
    seen = first_weights_of_runs(monkeypatch)
    out = tmp_path / "from_train"
    assert run(out, *NO_STEPS, "--model", model, "--init-from", str(sources[source])) == 0
    assert len(seen) == 1
    assert_same_weights(seen[0], weights(sources[source]))
    assert_same_weights(weights(out / "checkpoint.pt"), weights(sources[source]))


@pytest.mark.parametrize(("source", "model"), [("run", "cv-residual"), ("paper", "paper")])
def test_train_starts_from_a_checkpoint(tmp_path, monkeypatch, sources, source, model):
    seen = first_weights_of_training(monkeypatch)
    out = tmp_path / "from"
    assert train(out, "--model", model, "--init-from", str(sources[source])) == 0
    assert len(seen) == 1
    assert_same_weights(seen[0], weights(sources[source]))
    assert json.loads((out / "metrics.json").read_text())["config"]["init_from"] == str(
        sources[source]
    )


# 3. bad checkpoints: one line, exit status 2, nothing in --out


def _bad_checkpoint(tmp_path: Path, sources: dict, kind: str) -> tuple[Path, str]:
    """A bad --init-from of ``kind`` and the message it must give."""
    if kind == "missing":
        return tmp_path / "no" / "such.pt", "no such file"
    if kind == "random bytes":
        path = tmp_path / "random.pt"
        path.write_bytes(os.urandom(4096))
        return path, "not a checkpoint ("
    if kind == "empty":
        path = tmp_path / "empty.pt"
        path.write_bytes(b"")
        return path, "not a checkpoint ("
    if kind == "no weights":
        path = tmp_path / "metrics.pt"
        torch.save({"results": {}}, path)
        return path, "holds no model weights"
    if kind == "wrong shape":
        state = torch.load(sources["run"], weights_only=False)
        state["model"]["txpcnns.0.weight"] = torch.zeros(3, 3, 3, 3)
        path = tmp_path / "reshaped.pt"
        torch.save(state, path)
        return path, "weights do not fit the model"
    raise AssertionError(kind)


def assert_refused(capsys, out: Path, path: Path, message: str) -> None:
    captured = capsys.readouterr()
    assert "Traceback" not in captured.err
    assert captured.err.count("\n") == 1, captured.err
    assert captured.err.startswith(f"simloop: error: --init-from {path}: "), captured.err
    assert message in captured.err, captured.err
    assert captured.out == ""
    assert not out.exists(), sorted(p.name for p in out.rglob("*"))


@pytest.mark.parametrize("kind", ["missing", "random bytes", "empty", "no weights", "wrong shape"])
@pytest.mark.parametrize("command", COMMANDS)
def test_a_bad_checkpoint_is_one_line_and_writes_nothing(tmp_path, capsys, sources, command, kind):
    """Without --quiet and with the default recording on: nothing but the error line."""
    path, message = _bad_checkpoint(tmp_path, sources, kind)
    out = tmp_path / "out"
    model = ["--model", "cv-residual"] if command in ("train", "experiment") else []
    stream = [] if command == "demo" else ["--stream", "fake:lanes,fake:weave"]
    which = ["forgetting"] if command == "experiment" else []
    argv = [command, *which, *stream, "--out", str(out), *model, "--init-from", str(path)]
    assert main(argv) == 2
    assert_refused(capsys, out, path, message)


@pytest.mark.parametrize(
    ("command", "source", "model", "mine", "theirs"),
    [
        ("run", "paper", [], "cv-residual", "paper"),
        ("run", "run", ["--model", "paper"], "paper", "cv-residual"),
        ("train", "run", [], "paper", "cv-residual"),
        ("train", "cv", [], "paper", "cv-residual"),
        ("train", "paper", ["--model", "cv-residual"], "cv-residual", "paper"),
    ],
)
def test_a_checkpoint_of_the_other_variant_says_which_and_what_to_pass(
    tmp_path, capsys, sources, command, source, model, mine, theirs
):
    out = tmp_path / "out"
    argv = [command, "--stream", "fake:lanes", "--out", str(out), *model]
    assert main([*argv, "--init-from", str(sources[source])]) == 2
    expected = f"weights of the {theirs} model; this run uses {mine} (pass --model {theirs})\n"
    assert_refused(capsys, out, sources[source], expected)


@pytest.mark.parametrize(
    ("command", "source", "extra"),
    [
        ("run", "short", []),
        ("train", "run", ["--model", "cv-residual", "--obs-frames", "10", "--fut-frames", "20"]),
        ("train", "paper", ["--fut-frames", "30"]),
        ("experiment", "short", ["--model", "cv-residual"]),
    ],
)
def test_weights_of_other_frames_are_refused(tmp_path, capsys, sources, command, source, extra):
    out = tmp_path / "out"
    which = ["compare"] if command == "experiment" else []
    argv = [command, *which, "--stream", "fake:lanes", "--out", str(out), *extra]
    assert main([*argv, "--init-from", str(sources[source])]) == 2
    assert_refused(capsys, out, sources[source], "weights do not fit the model")


def test_a_refused_checkpoint_leaves_an_existing_out_as_it_was(tmp_path, capsys, sources):
    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    assert run(out, "--init-from", str(tmp_path / "missing.pt")) == 2
    assert "no such file" in capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]


# 4. an unknown --model


@pytest.mark.parametrize("command", COMMANDS)
def test_an_unknown_model_is_a_usage_error_naming_the_choices(tmp_path, capsys, command):
    out = tmp_path / "out"
    which = ["compare"] if command == "experiment" else []
    stream = [] if command == "demo" else ["--stream", "fake:lanes"]
    with pytest.raises(SystemExit) as exit_info:
        main([command, *which, *stream, "--out", str(out), "--model", "stgcnn"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"simloop {command}: error: ")
    assert "argument --model: invalid choice: 'stgcnn'" in err
    assert "'paper'" in err and "'cv-residual'" in err
    assert not out.exists()
