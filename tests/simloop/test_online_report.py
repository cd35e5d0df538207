"""Online and stress reports as a user reads them: files, numbers, plots, forgetting and BWT."""

import json
import warnings

import numpy as np
import pytest

from simloop import metrics as online_types
from simloop.errors import SimloopError
from simloop.metrics import OnlineMetrics, StressFigures
from simloop.report import (
    DEFAULT_STYLE,
    REPORT_FILE,
    online_summary,
    stress_summary,
    write_online_report,
    write_stress_report,
)
from simloop.report import online as online_report
from simloop.report import stress as stress_report
from tests.simloop.test_report import assert_readable_png, png_links, section, table_rows
from tests.typed_keys import key_mismatches

SEGMENT_TICKS = 600
EVAL_TICKS = (250, 550, 850, 1150, 1450, 1750)
# Held-out ADE (m) per evaluation of the stream a -> b -> c, hand-checkable:
# a: last 2.6, lowest before 1.4, at the end of its segment (tick 550) 1.6
#    -> forgetting +1.2, BWT term 1.6 - 2.6 = -1.0 (GEM's sign: the error grew)
# b: last 2.0, lowest before 1.9, at the end of its segment (tick 1150) 2.3
#    -> forgetting +0.1, BWT term 2.3 - 2.0 = +0.3 (later learning helped)
# mean forgetting 0.65, BWT -0.35
ABRUPT_CURVE = (
    {"a": 1.4},
    {"a": 1.6},
    {"a": 1.8, "b": 1.9},
    {"a": 2.1, "b": 2.3},
    {"a": 1.7, "b": 2.2, "c": 3.0},
    {"a": 2.6, "b": 2.0, "c": 2.5},
)
CV_HOLDOUT = {"a": 2.2, "b": 2.9, "c": 3.1}
"""CV's held-out ADE (m) per scenario; evaluation k adds 0.01 * k (its held-out set grew)."""


def make_online_metrics(
    stream=("a", "b", "c"),
    curve=ABRUPT_CURVE,
    strategy="dgsm",
    fallback=(1,),
    interrupted_in=None,
    online_curve=True,
) -> OnlineMetrics:
    """An ``OnlineMetrics`` as simloop.loop makes it, one segment per stream entry, built from
    the types (``test_example_metrics_hold_exactly_the_keys_of_their_types`` keeps its keys
    theirs)."""
    segments = []
    for index, name in enumerate(stream):
        past = list(dict.fromkeys(n for n in stream[:index] if n != name))
        segments.append(
            online_types.Segment(
                index=index,
                scenario=name,
                spec=f"fake:{name}?density={index + 1}",
                seed=100 + index,
                start_tick=index * SEGMENT_TICKS,
                block_ticks=SEGMENT_TICKS // 6,
                params={"density": index + 1},
                end_tick=(index + 1) * SEGMENT_TICKS,
                ticks=SEGMENT_TICKS,
                memory={p: 250 + 37 * k + 11 * index for k, p in enumerate(past)},
                weighted_ckld={
                    p: round(0.4 + 0.123 * k + 0.05 * index, 4) for k, p in enumerate(past)
                },
                weighted_ckld_interval={
                    p: [round(0.3 + 0.123 * k, 4), round(0.5 + 0.123 * k + 0.1 * index, 4)]
                    for k, p in enumerate(past)
                },
                divergence_fallback=index in fallback,
                divergence_cases=40 * (index + 1),
                allocation_tick=None if index in fallback else index * SEGMENT_TICKS + 50,
            )
        )
    names = list(dict.fromkeys([*stream, *([interrupted_in] if interrupted_in else [])]))
    online = {
        name: online_types.OnlineScore(
            ade=round(1.1 + 0.31 * k, 4),
            fde=round(2.7 + 0.53 * k, 4),
            cv_ade=round(2.0 + 0.2 * k, 4),
            cv_fde=round(5.0 + 0.4 * k, 4),
            gated_ade=round(1.05 + 0.3 * k, 4),
            gated_fde=round(2.6 + 0.5 * k, 4),
            predictions=500 + 7 * k,
            cv_predictions=40 + k,
            scored_agents=2000 + k,
            train_steps=60 + 3 * k,
            windows=400 + k,
            holdout_windows=90 + k,
            sim_seconds=60.0,
        )
        for k, name in enumerate(names)
    }
    forgetting_curve = [
        online_types.HoldoutPoint(
            tick=tick,
            sim_time=round(tick * 0.1, 1),
            current=stream[min(tick // SEGMENT_TICKS, len(stream) - 1)],
            ade=dict(ade),
            cv_ade={name: round(CV_HOLDOUT[name] + 0.01 * k, 4) for name in ade},
        )
        for k, (tick, ade) in enumerate(zip(EVAL_TICKS, curve, strict=False))
    ]
    online_points = [
        online_types.OnlinePoint(
            tick=tick,
            sim_time=round(tick * 0.1, 1),
            scenario=stream[tick // SEGMENT_TICKS],
            ade=round(1.0 + 0.001 * tick, 4),
            cv_ade=round(2.0 + 0.0005 * tick, 4),
            gated_ade=round(1.1 + 0.001 * tick, 4),
        )
        for tick in range(100, len(stream) * SEGMENT_TICKS, 100)
        if online_curve
    ]
    return online_types.OnlineMetrics(
        online=online,
        segments=segments,
        forgetting_curve=forgetting_curve,
        online_curve=online_points,
        realtime_factor=3.217,
        sim_seconds=len(stream) * SEGMENT_TICKS * 0.1 + (30.0 if interrupted_in else 0.0),
        seconds=55.93,
        rerun_seconds=4.2,
        rerun_share=0.0751,
        faults=online_types.Faults(simulator_restarts=2, sink_failures=1),
        train_steps=190,
        skipped_steps=3,
        projections=41,
        qp_failures=0,
        divergence_timing=online_types.DivergenceTiming(
            in_worker=True, waits=2, wait_seconds=12.5, worker_faults=0
        ),
        interrupted=interrupted_in is not None,
        rss_mb=[310.5, 322.25],
        config=online_types.OnlineRunConfig(
            loop={}, train={"strategy": strategy}, online={}, stream=""
        ),
    )


def test_example_metrics_hold_exactly_the_keys_of_their_types():
    for metrics in (
        make_online_metrics(),
        make_online_metrics(stream=("a", "b"), curve=(), interrupted_in="c", online_curve=False),
    ):
        assert key_mismatches(metrics, OnlineMetrics) == []
        assert metrics["segments"] and metrics["online"]


def test_stress_summary_forgetting_and_bwt_on_a_hand_checked_stream():
    figures = stress_summary(make_online_metrics())
    # what stress.json holds per run and what its type names are the same keys
    assert key_mismatches(figures, StressFigures) == []
    assert figures["final_scenario"] == "c"
    assert figures["earlier_scenarios"] == ["a", "b"]
    assert figures["forgetting"] == pytest.approx({"a": 1.2, "b": 0.1})
    assert figures["mean_forgetting"] == pytest.approx(0.65)
    assert figures["bwt_per_scenario"] == pytest.approx({"a": -1.0, "b": 0.3})
    assert figures["bwt"] == pytest.approx(-0.35)
    assert figures["final_holdout_ade"] == pytest.approx({"a": 2.6, "b": 2.0, "c": 2.5})
    assert figures["final_holdout_cv_ade"] == pytest.approx({"a": 2.25, "b": 2.95, "c": 3.15})
    assert figures["mean_final_holdout_cv_ade"] == pytest.approx((2.25 + 2.95 + 3.15) / 3)
    assert figures["mean_online_ade"] == pytest.approx((1.1 + 1.41 + 1.72) / 3)
    assert figures["mean_online_cv_ade"] == pytest.approx((2.0 + 2.2 + 2.4) / 3)


def test_recurring_stream_leaves_out_the_scenario_running_at_the_end():
    curve = (
        {"a": 1.4},
        {"a": 1.6},
        {"a": 1.8, "b": 1.9},
        {"a": 2.1, "b": 2.3},
        {"a": 1.2, "b": 2.2},
        {"a": 1.0, "b": 2.5},
    )
    figures = stress_summary(make_online_metrics(stream=("a", "b", "a"), curve=curve))
    assert figures["earlier_scenarios"] == ["b"]
    assert figures["forgetting"] == pytest.approx({"b": 2.5 - 1.9})
    assert figures["bwt"] == pytest.approx(2.3 - 2.5)


def test_empty_curve_gives_no_forgetting_rather_than_a_number():
    figures = stress_summary(make_online_metrics(curve=(), online_curve=False))
    assert figures["forgetting"] == {"a": None, "b": None}
    assert figures["mean_forgetting"] is None and figures["bwt"] is None
    assert figures["final_holdout_ade"] == {}


def test_online_report_writes_plots_and_the_numbers(tmp_path):
    metrics = make_online_metrics()
    report = write_online_report(metrics, tmp_path / "online")
    assert report == tmp_path / "online" / REPORT_FILE
    text = report.read_text()
    assert {p.name for p in png_links(report)} == {
        "forgetting_curve.png",
        "online_ade.png",
        "memory_per_segment.png",
    }
    for link in png_links(report):
        assert_readable_png(link)
    for unit in ("metres (m)", "seconds (s)", "nats"):
        assert unit in text
    summary = dict(table_rows(section(text, "Summary")))
    assert summary["strategy"] == "dgsm"
    assert summary["stream"] == "s1 a → s2 b → s3 c"
    assert summary["realtime factor (simulated s per wall s)"] == "3.22x"
    assert summary["Rerun share of wall time (%)"] == "7.5"
    assert summary["simulator restarts"] == "2" and summary["sink failures"] == "1"
    assert summary["train steps (skipped)"] == "190 (3)"
    assert summary["gradient projections"] == "41"
    assert summary["mean forgetting (m)"] == "+0.650"
    assert summary["BWT (m, - = error grew)"] == "-0.350"
    assert summary["mean online CV ADE over scenarios (m)"] == "2.200"
    assert summary["mean last held-out ADE (m)"] == f"{(2.6 + 2.0 + 2.5) / 3:.3f}"
    assert summary["mean last held-out CV ADE (m)"] == f"{(2.25 + 2.95 + 3.15) / 3:.3f}"
    scores = table_rows(section(text, "Online error per scenario"))
    assert [row[:11] for row in scores] == [
        [
            name,
            f"{s['ade']:.3f}",
            f"{s['cv_ade']:.3f}",
            f"{s['ade'] / s['cv_ade']:.2f}x",
            f"{s['gated_ade']:.3f}",
            f"{s['fde']:.3f}",
            f"{s['cv_fde']:.3f}",
            str(s["predictions"]),
            str(s["cv_predictions"]),
            str(s["scored_agents"]),
            str(s["train_steps"]),
        ]
        for name, s in metrics["online"].items()
    ]
    segments = table_rows(section(text, "Segments"))
    assert [row[0] for row in segments] == ["s1 a", "s2 b", "s3 c"]
    third = metrics["segments"][2]
    assert segments[2][1] == third["spec"]
    assert segments[2][3:5] == ["120.00", "60.00"]
    assert segments[2][5] == f"a: {third['memory']['a']}, b: {third['memory']['b']}"
    assert segments[2][6] == str(sum(third["memory"].values()))
    (low_a, high_a), (low_b, high_b) = (third["weighted_ckld_interval"][p] for p in "ab")
    assert (
        segments[2][7] == f"a: {third['weighted_ckld']['a']:.3f} ({low_a:.3f}-{high_a:.3f}), "
        f"b: {third['weighted_ckld']['b']:.3f} ({low_b:.3f}-{high_b:.3f})"
    )
    assert segments[1][8].startswith("yes") and segments[2][8] == "no"
    holdout = table_rows(section(text, "Held-out ADE at the end of the run"))
    assert holdout[0] == [
        "a",
        "1.400",
        "1.400",
        "1.600",
        "2.600",
        "2.250",
        f"{2.6 / 2.25:.2f}x",
        "+1.200",
        "-1.000",
    ]
    assert holdout[1] == [
        "b",
        "1.900",
        "1.900",
        "2.300",
        "2.000",
        "2.950",
        f"{2.0 / 2.95:.2f}x",
        "+0.100",
        "+0.300",
    ]
    assert holdout[2][0] == "c (current at the end)" and holdout[2][7:] == ["", ""]
    assert not [p for p in report.parent.iterdir() if p.name.endswith(".tmp")]


def test_interrupted_run_with_empty_curves_still_reports(tmp_path):
    metrics = make_online_metrics(
        stream=("a", "b"), curve=(), fallback=(), interrupted_in="c", online_curve=False
    )
    report = write_online_report(metrics, tmp_path)
    text = report.read_text()
    assert png_links(report) == [tmp_path / "memory_per_segment.png"]
    assert not (tmp_path / "forgetting_curve.png").exists()
    assert "**Interrupted**" in text and "No forgetting curve" in text
    assert "No held-out evaluation was made" in text
    segments = table_rows(section(text, "Segments"))
    assert segments[-1][:5] == ["s3 c", "(interrupted, not recorded)", "", "120.00", "30.00"]
    assert dict(table_rows(section(text, "Summary")))["interrupted"] == "yes"
    assert stress_summary(metrics)["earlier_scenarios"] == ["a", "b"]


def test_online_summary_lists_scores_realtime_factor_faults_and_last_holdout():
    metrics = make_online_metrics()
    lines = online_summary(metrics).splitlines()
    assert lines[0] == "dgsm online: a → b → c"
    assert lines[1].split()[:5] == ["scenario", "ADE", "m", "CV", "ADE"]
    a = ["a", "1.100", "2.000", "1.050", "2.700", "5.000", "500", "60", "2.600", "2.250"]
    c = ["c", "1.720", "2.400", "1.650", "3.760", "5.800", "514", "66", "2.500", "3.150"]
    assert lines[3].split() == a and lines[5].split() == c
    assert "realtime factor 3.22x" in lines[-1]
    assert "2 simulator restarts, 1 sink failures" in lines[-1]


def test_stress_report_compares_strategies_per_perturbation(tmp_path):
    recurring_curve = (
        {"a": 1.5},
        {"a": 1.3},
        {"a": 1.6, "b": 2.0},
        {"a": 1.9, "b": 1.8},
        {"a": 1.4, "b": 2.4},
        {"a": 1.2, "b": 2.6},
    )
    runs = {
        "abrupt": {
            "vanilla": make_online_metrics(strategy="vanilla", fallback=()),
            "dgsm": make_online_metrics(curve=(), online_curve=False),
        },
        "recurring": {
            "vanilla": make_online_metrics(("a", "b", "a"), recurring_curve, "vanilla", ()),
            "dgsm": make_online_metrics(("a", "b", "a"), recurring_curve[:5]),
        },
    }
    report = write_stress_report(runs, tmp_path / "stress")
    out = report.parent
    assert {p.name for p in png_links(report)} == {
        "holdout_ade_1_abrupt.png",
        "holdout_ade_2_recurring.png",
        "stress_forgetting.png",
    }
    for link in png_links(report):
        assert_readable_png(link)
    stored = json.loads((out / "stress.json").read_text())["runs"]
    assert stored == {p: {s: stress_summary(m) for s, m in by.items()} for p, by in runs.items()}
    rows = {
        (r[0], r[1]): r
        for r in table_rows(section(report.read_text(), "Figures per perturbation and strategy"))
    }
    assert rows[("abrupt", "vanilla")][2:4] == ["+0.650", "-0.350"]
    assert rows[("abrupt", "vanilla")][4:8] == [
        f"{(1.1 + 1.41 + 1.72) / 3:.3f}",
        "2.200",
        f"{(2.6 + 2.0 + 2.5) / 3:.3f}",
        f"{(2.25 + 2.95 + 3.15) / 3:.3f}",
    ]
    assert rows[("abrupt", "vanilla")][8] == "a: +1.200, b: +0.100"
    assert rows[("abrupt", "dgsm")][2:4] == ["", ""]
    assert rows[("recurring", "vanilla")][2] == f"{2.6 - 1.8:+.3f}"
    assert rows[("recurring", "dgsm")][2] == f"{2.4 - 1.8:+.3f}"
    assert rows[("recurring", "dgsm")][9:] == ["3.22x", "2", "no"]


def test_a_sweep_stopped_before_any_forgetting_was_measured_still_draws_its_bars(tmp_path):
    """A sweep stopped early: every strategy's forgetting and BWT are n/a. The bars panel is
    drawn without a layout warning (NaN bars collapsed its axes: a "simloop: warning:" line
    before "interrupted")."""
    runs = {
        "abrupt": {
            strategy: make_online_metrics(curve=(), strategy=strategy, online_curve=False)
            for strategy in ("vanilla", "gsm")
        }
    }
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        report = write_stress_report(runs, tmp_path / "stress")
    assert_readable_png(report.parent / "stress_forgetting.png")


def test_bad_metrics_name_the_run_and_field_and_write_nothing(tmp_path):
    broken = make_online_metrics()
    del broken["segments"][1]["end_tick"]
    with pytest.raises(
        SimloopError,
        match=r"online report: segments\[1\] lacks the key "
        r"'end_tick'$",
    ):
        write_online_report(broken, tmp_path / "online")
    bad_curve = make_online_metrics()
    bad_curve["forgetting_curve"][2]["ade"]["a"] = "1.8"
    with pytest.raises(SimloopError, match=r"runs\['drift'\]\['gsm'\]: forgetting_curve\[2\]"):
        write_stress_report({"drift": {"gsm": bad_curve}}, tmp_path / "stress")
    with pytest.raises(SimloopError, match=r"runs\['drift'\] must be a non-empty object"):
        write_stress_report({"drift": {}}, tmp_path / "stress")
    assert not (tmp_path / "online").exists() and not (tmp_path / "stress").exists()


def test_online_metrics_are_checked_by_the_types_of_their_fields(tmp_path):
    for change, message in (
        (lambda m: m["segments"][0].update(seed="7"), r"segments\[0\]: key 'seed' is '7', not a"),
        (lambda m: m["segments"][2].pop("divergence_cases"), r"segments\[2\] lacks the key"),
        (lambda m: m["config"].pop("stream"), "config lacks the key 'stream'"),
        (lambda m: m["faults"].update(sink_failures=-1), "faults: key 'sink_failures' is -1"),
        (lambda m: m.update(rss_mb=["1"]), r"key 'rss_mb' is \['1'\], not a list of numbers"),
        (lambda m: m.update(interrupted=0), "key 'interrupted' is 0, not true or false"),
        (lambda m: m["online"]["b"].update(windows=None), r"online\['b'\]: key 'windows'"),
    ):
        broken = make_online_metrics()
        change(broken)
        with pytest.raises(SimloopError, match="^online report: " + message):
            write_online_report(broken, tmp_path / "online")
    assert not (tmp_path / "online").exists()


def test_online_summary_states_the_bwt_sign():
    footer = online_summary(make_online_metrics()).splitlines()[-1]
    assert "mean forgetting +0.650 m, BWT -0.350 m (negative = error grew)" in footer


def _dashed(ax) -> dict[tuple, list]:
    """y data of the dashed lines of ``ax`` by colour (the legend's empty proxy left out)."""
    lines = {}
    for line in ax.get_lines():
        if line.get_linestyle() == "--" and len(line.get_ydata()):
            lines.setdefault(tuple(line.get_color()), []).append(list(line.get_ydata()))
    return lines


def test_plots_draw_cv_dashed_in_each_scenario_colour_with_a_cv_legend_entry():
    metrics = make_online_metrics()
    names = ["a", "b", "c"]
    colour = online_report.scenario_colours(names, DEFAULT_STYLE)
    ax = online_report.forgetting_curve_figure(metrics, names, DEFAULT_STYLE).axes[0]
    dashed = _dashed(ax)
    for name in names:
        measured = [p["cv_ade"][name] for p in metrics["forgetting_curve"] if name in p["cv_ade"]]
        assert dashed[tuple(colour[name])] == [pytest.approx(measured)]
    assert any(t.get_text().startswith("CV") for t in ax.get_legend().get_texts())
    ax = online_report.online_ade_figure(metrics, names, DEFAULT_STYLE).axes[0]
    dashed = _dashed(ax)
    for name in names:
        points = [p["cv_ade"] for p in metrics["online_curve"] if p["scenario"] == name]
        assert dashed[tuple(colour[name])] == [pytest.approx(points)]
    assert any(t.get_text().startswith("CV") for t in ax.get_legend().get_texts())
    runs = {"vanilla": make_online_metrics(strategy="vanilla"), "dgsm": metrics}
    ax = stress_report.stress_curve_figure("abrupt", runs, DEFAULT_STYLE).axes[0]
    means = [np.mean(list(p["cv_ade"].values())) for p in metrics["forgetting_curve"]]
    assert list(_dashed(ax).values()) == [[pytest.approx(means)]]
    assert any(t.get_text().startswith("CV") for t in ax.get_legend().get_texts())


def test_online_metrics_without_cv_are_refused_naming_the_key(tmp_path):
    for where, entry in (
        (r"online\['a'\]", lambda m: m["online"]["a"]),
        (r"forgetting_curve\[0\]", lambda m: m["forgetting_curve"][0]),
        (r"online_curve\[0\]", lambda m: m["online_curve"][0]),
    ):
        broken = make_online_metrics()
        del entry(broken)["cv_ade"]
        with pytest.raises(SimloopError, match=where + r" lacks the key 'cv_ade'$"):
            write_online_report(broken, tmp_path / "online")
    assert not (tmp_path / "online").exists()
