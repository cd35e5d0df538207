"""``python -m bench faults`` classifies what the real command did against what a case
promised: clean, wrong exit status, a file lost, a file left behind, an unclear message."""

from pathlib import Path

from bench import faults


def spec_case(spec: str, **promise) -> faults.Case:
    def setup(folder: Path) -> faults.Trial:
        trial = faults._generate_case(spec)(folder)
        for key, value in promise.items():
            setattr(trial, key, value)
        return trial

    return faults.Case(f"spec/{spec}", setup)


def outcome(case: faults.Case, folder: Path) -> str:
    return faults.run_case(case, folder)["outcome"]


def test_a_kept_promise_is_clean_and_each_broken_one_is_named(tmp_path):
    for name, case in {
        "clean": spec_case("nosuch:merge"),
        "wrong_exit": spec_case("nosuch:merge", status=0),
        "unclear": spec_case("nosuch:merge", stderr="warning"),
        "half_written": spec_case("nosuch:merge", absent=[tmp_path / "half_written" / "left"]),
        "lost": spec_case("nosuch:merge", keep={tmp_path / "nowhere": b"gone"}),
    }.items():
        folder = tmp_path / name
        folder.mkdir()
        (folder / "left").touch()
        assert outcome(case, folder) == name


def test_the_sweep_has_at_least_60_cases_with_distinct_names():
    names = [case.name for case in faults.cases()]
    assert len(names) >= 60 and len(set(names)) == len(names)
