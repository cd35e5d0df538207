"""``python -m bench mutants``: the score it reports from mutmut's results, the config each
module runs with, and its option errors (running mutmut itself takes minutes: not a test)."""

import json
import tomllib

import pytest

from bench import mutants
from bench.__main__ import main


def test_score_counts_timeouts_as_killed_and_leaves_skipped_mutants_out():
    # 6 killed + 1 timeout = 7 noticed; 2 survived + 1 without tests = 3 not; 4 skipped aside:
    # 7 / 10 = 0.7.
    counts = {"killed": 6, "timeout": 1, "survived": 2, "no tests": 1, "skipped": 4}
    assert mutants.figures_of(counts) == {
        "mutants": 14,
        "killed": 7,
        "survived": 2,
        "no_tests": 1,
        "not_judged": 4,
        "score": 0.7,
    }
    assert mutants.figures_of({"skipped": 2})["score"] is None


def test_summary_reads_mutmuts_exit_codes(tmp_path):
    # mutmut's exit codes: 1 killed, 0 survived, 33 no tests, 36 timeout -> 2 of 4 noticed.
    meta = tmp_path / "online.py.meta"
    codes = {"a__mutmut_1": 1, "a__mutmut_2": 0, "b__mutmut_1": 33, "b__mutmut_2": 36}
    meta.write_text(json.dumps({"exit_code_by_key": codes}))
    figures = mutants.summarise(meta)
    assert (figures["killed"], figures["survived"], figures["no_tests"]) == (2, 1, 1)
    assert figures["score"] == 0.5


def test_each_module_is_mutated_alone_with_its_own_tests():
    for module, tests in mutants.MODULES.items():
        config = tomllib.loads(mutants.mutmut_config(module, tests))["tool"]["mutmut"]
        assert config["only_mutate"] == [module]
        assert config["pytest_add_cli_args_test_selection"] == list(tests)
        assert mutants.workdir(module).parent == mutants.WORK
    assert len({mutants.workdir(m) for m in mutants.MODULES}) == len(mutants.MODULES)


def test_missing_results_and_unknown_modules_are_one_line_errors(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(mutants, "WORK", tmp_path)
    assert main(["mutants", "--no-run", "--modules", "dgsm/gem.py"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "gem.py.meta" in err and "no mutmut results" in err
    with pytest.raises(SystemExit) as exit_info:
        main(["mutants", "--modules", "dgsm/nope.py"])
    assert exit_info.value.code == 2
    assert "dgsm/nope.py" in capsys.readouterr().err
