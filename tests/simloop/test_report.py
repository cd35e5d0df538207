"""Reports as a user reads them: files written, numbers shown, plots readable, fits right."""

import json
import re
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from dgsm.trainer import OfflineMetrics
from simloop.errors import SimloopError
from simloop.report import (
    DEFAULT_STYLE,
    REPORT_FILE,
    fit_line,
    format_table,
    load_metrics,
    memory_per_past_task,
    summary_table,
    write_compare_report,
    write_forgetting_report,
    write_memory_report,
    write_run_report,
)
from tests.typed_keys import key_mismatches

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
MEMORY_STRATEGIES = {"gsm", "dgsm", "replay", "agem"}


def lower(n, value):
    """An n x n matrix of value(i, j) on and below the diagonal, None above."""
    return [[round(value(i, j), 5) if j <= i else None for j in range(n)] for i in range(n)]


def make_metrics(
    names, strategy="dgsm", ade=None, fde=None, fallback=(), m_cl=3500, weighted_ckld=None
) -> OfflineMetrics:
    """An ``OfflineMetrics`` as dgsm.trainer makes it, with distinct numbers in every cell
    (``test_example_metrics_hold_exactly_the_keys_of_their_type`` keeps its keys the type's)."""
    n = len(names)
    ade = ade or lower(n, lambda i, j: 1.0 + 0.37 * j + 0.211 * (i - j) + 0.0137 * i)
    fde = fde or [[None if v is None else round(2.1 * v + 0.05, 5) for v in row] for row in ade]

    def scale(matrix, k):
        return [[None if v is None else round(k * v, 5) for v in row] for row in matrix]

    measures = strategy == "dgsm"
    if weighted_ckld is None:
        weighted_ckld = [
            [round(0.3 + 0.41 * c + 0.17 * r, 5) for r in range(c)] if measures else []
            for c in range(n)
        ]
    allocation = []
    for c in range(n):
        if strategy not in MEMORY_STRATEGIES or c == 0:
            allocation.append([0] * c)
        elif strategy == "dgsm" and c not in fallback:
            top = max(weighted_ckld[c])
            allocation.append([int(m_cl // c * w / top + 0.5) for w in weighted_ckld[c]])
        else:
            allocation.append([m_cl // c] * c)
    memory = [int(sum(a)) for a in allocation]
    seconds_per_epoch = [round(0.5 + 0.0004 * m + 0.01 * c, 4) for c, m in enumerate(memory)]
    last = n - 1
    matrices = {"ade": ade, "fde": fde, "min_ade": scale(ade, 0.6), "min_fde": scale(fde, 0.55)}
    return {
        "strategy": strategy,
        "scenarios": list(names),
        **matrices,
        "cv_ade": [round(3.0 + 0.1 * c, 5) for c in range(n)],
        "cv_fde": [round(7.0 + 0.2 * c, 5) for c in range(n)],
        "ckld": [
            [weighted_ckld[c][r] if r < len(weighted_ckld[c]) else None for r in range(n)]
            for c in range(n)
        ],
        "weighted_ckld": weighted_ckld,
        "weighted_ckld_interval": [
            [[round(0.9 * w, 5), round(1.2 * w, 5)] for w in row] for row in weighted_ckld
        ],
        "mdn_heldout_nll": [round(-40.0 - c, 5) if measures and c else None for c in range(n)],
        "allocation": allocation,
        "divergence_fallback": [c in fallback for c in range(n)],
        "memory_samples_used": memory,
        "train_seconds": [round(3 * s, 3) for s in seconds_per_epoch],
        "seconds_per_epoch": seconds_per_epoch,
        "epochs_run": [3] * n,
        "best_epoch": [1 + c % 3 for c in range(n)],
        "projections": 17,
        "qp_failures": 1,
        "skipped_steps": 2,
        "config": {"strategy": strategy, "seed": 0},
        **{f"avg_{key}": round(float(np.mean(m[last])), 5) for key, m in matrices.items()},
        "forgetting": [
            round(ade[last][j] - min(ade[i][j] for i in range(j, last)), 5) for j in range(last)
        ],
        # GEM's sign: ADE right after learning j minus ADE of j at the end
        "bwt": (
            round(float(np.mean([ade[j][j] - ade[last][j] for j in range(last)])), 5)
            if last
            else 0.0
        ),
    }


def png_links(report: Path) -> list[Path]:
    """The image files a markdown report links to, resolved next to it."""
    links = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", report.read_text())
    return [report.parent / link for link in links]


def assert_readable_png(path: Path) -> None:
    """A real PNG file, decodable, of a size a screen shows well."""
    assert path.read_bytes()[:8] == PNG_MAGIC
    with Image.open(path) as image:
        image.verify()
    with Image.open(path) as image:
        width, height = image.size
    assert 400 <= width <= 2500 and 250 <= height <= 2500, (path.name, width, height)


def section(text: str, title: str) -> str:
    """The markdown between heading ``## title`` and the next heading."""
    return text.split(f"## {title}\n", 1)[1].split("\n## ", 1)[0]


def table_rows(block: str) -> list[list[str]]:
    """Cells of the markdown table rows in ``block`` (header and rule left out)."""
    lines = [line for line in block.splitlines() if line.startswith("|")]
    return [[c.strip() for c in line.strip("|").split(" | ")] for line in lines[2:]]


def test_run_report_shows_matrices_summary_and_links_to_images(tmp_path):
    metrics = make_metrics(["merge", "roundabout", "intersection"], fallback=(1,))
    report = write_run_report(metrics, tmp_path / "run")
    text = report.read_text()
    assert report == tmp_path / "run" / REPORT_FILE
    links = png_links(report)
    assert {p.name for p in links} == {
        "error_matrix.png",
        "forgetting_vs_wckld.png",
        "cost_vs_memory.png",
    }
    for link in links:
        assert_readable_png(link)
    for word in ("metres", "seconds", "nats", "negative means the error grew", "(GEM)"):
        assert word in text
    summary = table_rows(section(text, "Summary"))[0]
    cv_ade, cv_fde = (sum(metrics[k]) / 3 for k in ("cv_ade", "cv_fde"))
    assert summary[:8] == [
        f"{metrics['avg_ade']:.3f}",
        f"{cv_ade:.3f}",
        f"{metrics['avg_ade'] / cv_ade:.2f}x",
        f"{metrics['avg_fde']:.3f}",
        f"{cv_fde:.3f}",
        f"{metrics['avg_min_ade']:.3f}",
        f"{metrics['avg_min_fde']:.3f}",
        f"{metrics['bwt']:+.3f}",
    ]
    assert summary[8:10] == ["17", "1"]
    assert summary[10] == f"{sum(metrics['train_seconds']):.2f}"
    for key, title in (("ade", "ADE matrix (m)"), ("fde", "FDE matrix (m)")):
        *rows, cv_row = table_rows(section(text, title))
        for i, row in enumerate(rows):
            expected = [f"{v:.3f}" if v is not None else "" for v in metrics[key][i]]
            assert row[1:] == expected
            assert row[i + 2 :] == [""] * (len(rows) - i - 1)
        assert cv_row == ["CV (constant velocity)", *(f"{v:.3f}" for v in metrics[f"cv_{key}"])]
    allocation = table_rows(section(text, "Memory allocation"))
    assert allocation[1][1] == f"merge: {metrics['allocation'][1][0]}"
    assert allocation[1][4].startswith("yes") and allocation[2][4] == "no"
    assert allocation[2][2] == str(metrics["memory_samples_used"][2])
    assert allocation[2][3] == ", ".join(
        f"{n}: {w:.3f} ({low:.3f}-{high:.3f})"
        for n, w, (low, high) in zip(
            ["merge", "roundabout"],
            metrics["weighted_ckld"][2],
            metrics["weighted_ckld_interval"][2],
            strict=True,
        )
    )
    per_scenario = table_rows(section(text, "Per scenario"))
    assert [row[3] for row in per_scenario[:2]] == [f"{f:+.3f}" for f in metrics["forgetting"]]
    for i, row in enumerate(per_scenario):
        cv, cv_fde = metrics["cv_ade"][i], metrics["cv_fde"][i]
        assert row[4:7] == [f"{cv:.3f}", f"{metrics['ade'][2][i] / cv:.2f}x", f"{cv_fde:.3f}"]


def test_two_scenario_vanilla_run_has_no_divergence_plot_and_no_dangling_links(tmp_path):
    metrics = make_metrics(["a", "b"], strategy="vanilla")
    report = write_run_report(metrics, tmp_path)
    assert not (tmp_path / "forgetting_vs_wckld.png").exists()
    assert "No forgetting plot" in report.read_text()
    assert {p.name for p in png_links(report)} == {"error_matrix.png", "cost_vs_memory.png"}
    assert all(p.exists() for p in png_links(report))
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


def test_rewriting_a_report_replaces_it_and_bad_metrics_write_nothing(tmp_path):
    metrics = make_metrics(["a", "b"])
    write_run_report(metrics, tmp_path / "run")
    changed = make_metrics(["a", "b"], ade=lower(2, lambda i, j: 4.0 + i + 0.5 * j))
    text = write_run_report(changed, tmp_path / "run").read_text()
    assert f"{changed['avg_ade']:.3f}" in text and f"{metrics['avg_ade']:.3f}" not in text
    broken = dict(metrics, fde=[[1.0]])
    with pytest.raises(SimloopError, match="'fde' must be a 2 x 2 matrix"):
        write_run_report(broken, tmp_path / "bad")
    no_cv = dict(metrics, cv_ade=[3.0, None])
    with pytest.raises(SimloopError, match=r"metrics: cv_ade\[1\] is None, not a number"):
        write_run_report(no_cv, tmp_path / "bad")
    assert not (tmp_path / "bad").exists()


def test_load_metrics_names_the_file_and_line(tmp_path):
    good = tmp_path / "metrics.json"
    metrics = make_metrics(["a", "b", "c"], strategy="gsm")
    good.write_text(json.dumps(metrics, indent=1))
    assert load_metrics(good) == metrics
    bad = tmp_path / "bad.json"
    bad.write_text('{\n "strategy": "gsm",\n oops\n}')
    with pytest.raises(SimloopError, match=rf"{re.escape(str(bad))}:3: not valid JSON"):
        load_metrics(bad)
    partial = tmp_path / "partial.json"
    partial.write_text(json.dumps({k: v for k, v in metrics.items() if k != "bwt"}))
    with pytest.raises(SimloopError, match=r"partial.json: metrics lack the key\(s\) 'bwt'"):
        load_metrics(partial)


def test_example_metrics_hold_exactly_the_keys_of_their_type():
    for strategy in ("dgsm", "gsm", "vanilla"):
        metrics = make_metrics(["a", "b", "c"], strategy)
        assert key_mismatches(metrics, OfflineMetrics) == [], strategy
        assert set(metrics) == OfflineMetrics.__required_keys__


def test_metrics_values_are_checked_by_the_type_of_their_field(tmp_path):
    metrics = make_metrics(["a", "b"])
    for key, value, message in (
        ("skipped_steps", -1, "key 'skipped_steps' is -1, not a non-negative integer"),
        ("strategy", 3, "key 'strategy' is 3, not a string"),
        ("bwt", None, "key 'bwt' is None, not a number"),
        ("config", [], r"key 'config' is \[\], not an object"),
        ("train_seconds", [1.0, "x"], "key 'train_seconds' is .*, not a list of numbers"),
        ("epochs_run", [3], r"key 'epochs_run' must hold one entry per scenario \(2\)"),
        ("ckld", None, r"key 'ckld' must be a 2 x 2 matrix \(nested lists\)"),
    ):
        with pytest.raises(SimloopError, match=f"^metrics: {message}$"):
            write_run_report(dict(metrics, **{key: value}), tmp_path / "bad")
    assert not (tmp_path / "bad").exists()


def test_summary_table_lists_final_errors_and_bwt_sign():
    metrics = make_metrics(["merge", "roundabout", "intersection"], strategy="gsm")
    text = summary_table(metrics)
    lines = text.splitlines()
    assert lines[0].startswith("gsm on merge → roundabout → intersection")
    assert lines[1].split()[:7] == ["scenario", "ADE", "m", "CV", "ADE", "m", "ADE/CV"]
    row = lines[3].split()
    assert row[:2] == ["d1", "merge"]
    ade, cv_ade = metrics["ade"][2][0], metrics["cv_ade"][0]
    assert row[2:5] == [f"{ade:.3f}", f"{cv_ade:.3f}", f"{ade / cv_ade:.2f}x"]
    assert row[5:7] == [f"{metrics['fde'][2][0]:.3f}", f"{metrics['cv_fde'][0]:.3f}"]
    assert row[7:9] == [f"{metrics[k][2][0]:.3f}" for k in ("min_ade", "min_fde")]
    assert row[9] == f"{metrics['forgetting'][0]:+.3f}"
    average = next(line for line in lines if line.startswith("average")).split()
    mean_cv = sum(metrics["cv_ade"]) / 3
    assert average[1:4] == [
        f"{metrics['avg_ade']:.3f}",
        f"{mean_cv:.3f}",
        f"{metrics['avg_ade'] / mean_cv:.2f}x",
    ]
    assert average[4:] == [
        f"{sum(metrics['cv_fde']) / 3:.3f}" if k == "cv" else f"{metrics[k]:.3f}"
        for k in ("avg_fde", "cv", "avg_min_ade", "avg_min_fde")
    ]
    assert f"BWT {metrics['bwt']:+.3f} m (negative = error grew)" in text


def test_model_to_cv_ratio_is_na_where_cv_is_exact():
    assert DEFAULT_STYLE.versus(2.0, 0.5) == "4.00x"
    assert DEFAULT_STYLE.versus(2.0, 1e-4) == "n/a" and DEFAULT_STYLE.versus(None, 1.0) == "n/a"


def test_format_table_escapes_pipes_and_rejects_ragged_rows():
    table = format_table(["name", "value"], [["a|b", 1.5], ["c", None]])
    assert table.splitlines() == ["| name | value |", "|:---|---:|", "| a\\|b | 1.5 |", "| c |  |"]
    with pytest.raises(SimloopError, match="row 1 has 1 cells, the header has 2"):
        format_table(["name", "value"], [["a", 1], ["b"]])


def test_fit_line_matches_hand_computation():
    fit = fit_line([1.0, 2.0, 3.0], [1.0, 3.0, 2.0])
    assert fit.slope == pytest.approx(0.5) and fit.intercept == pytest.approx(1.0)
    assert fit.r == pytest.approx(0.5) and fit.points == 3
    assert fit_line([0.0, 1.0, 2.0], [4.0, 2.0, 0.0]).r == pytest.approx(-1.0)
    flat = fit_line([2.0, 2.0], [1.0, 3.0])
    assert flat.slope is None and flat.r is None
    assert fit_line([1.0], [2.0]).r is None


def pair(second, wckld, forgetting, strategy="dgsm", fallback=False):
    """Experiment I run: d1 = 'base' (ADE 2.0, FDE 5.0) then ``second``."""
    return make_metrics(
        ["base", second],
        strategy=strategy,
        ade=[[2.0, None], [2.0 + forgetting, 3.0]],
        fde=[[5.0, None], [5.0 + 2 * forgetting, 6.0]],
        weighted_ckld=[[], [wckld]] if wckld is not None else [[], []],
        fallback=(1,) if fallback else (),
    )


def test_forgetting_report_fits_a_line_per_strategy(tmp_path):
    runs = [
        pair("b", 1.0, 1.0),
        pair("c", 2.0, 3.0),
        pair("d", 3.0, 2.0),
        pair("e", 9.0, -5.0, fallback=True),
        pair("b", None, 2.0, "vanilla"),
        pair("c", None, 4.0, "vanilla"),
        pair("d", None, 6.0, "vanilla"),
    ]
    report = write_forgetting_report(runs, tmp_path)
    text = report.read_text()
    assert_readable_png(tmp_path / "forgetting_vs_wckld.png")
    assert all(p.exists() for p in png_links(report))
    fits = {row[0]: row for row in table_rows(section(text, "Fit per strategy"))}
    assert fits["dgsm"][1:] == ["3", "+0.5000", "0.500", "+1.0000", "0.500"]
    assert fits["vanilla"][1:] == ["3", "+2.0000", "1.000", "+4.0000", "1.000"]
    rows = table_rows(section(text, "Pairs"))
    by_run = {(row[0], row[2]): row for row in rows}
    assert by_run[("dgsm", "c")][3] == "2.000 (1.800-2.400)"  # the interval over repeats
    assert by_run[("dgsm", "c")][4:9] == ["2.000", "5.000", "3.000", "+3.000", "+150.0"]
    assert by_run[("dgsm", "c")][11] == "7.000"
    assert by_run[("vanilla", "d")][3] == "3.000 (2.700-3.600)"  # measured by dgsm's run
    assert by_run[("dgsm", "e")][3] == "9.000 (8.100-10.800) (unreliable)"
    assert by_run[("vanilla", "c")][12] == "+8.000"


def test_forgetting_report_rejects_a_run_without_a_pair(tmp_path):
    with pytest.raises(SimloopError, match=r"runs\[1\] \(dgsm on solo\) must start with two"):
        write_forgetting_report([pair("b", 1.0, 1.0), make_metrics(["solo"])], tmp_path)


def test_memory_report_tables_each_memory_size(tmp_path):
    names = ["a", "b", "c"]
    runs = [make_metrics(names, "vanilla", ade=lower(3, lambda i, j: 3.0 + 0.5 * (i - j)))]
    for m_cl, gain in ((200, 0.1), (1000, 0.2), (2000, 0.3)):
        runs.append(
            make_metrics(
                names,
                "gsm",
                m_cl=m_cl,
                ade=lower(3, lambda i, j, g=gain: 3.0 + (0.5 - g) * (i - j)),
            )
        )
    assert [memory_per_past_task(r) for r in runs] == [0, 100, 500, 1000]
    report = write_memory_report(runs[::-1], tmp_path)
    assert_readable_png(tmp_path / "memory.png")
    rows = table_rows(section(report.read_text(), "a → b → c"))
    assert [row[0] for row in rows] == ["0", "100", "500", "1000"]
    assert [row[2] for row in rows] == [f"{r['avg_ade']:.3f}" for r in runs]
    assert [row[3] for row in rows] == [f"{sum(r['cv_ade']) / 3:.3f}" for r in runs]
    assert [row[5] for row in rows] == [f"{r['avg_fde']:.3f}" for r in runs]
    with pytest.raises(SimloopError, match=r"runs\[0\] and runs\[1\] are both 100 samples"):
        write_memory_report([runs[1], runs[1]], tmp_path)


def test_compare_report_gives_dgsm_to_gsm_ratios(tmp_path):
    names = ["a", "b", "c"]
    runs = [make_metrics(names, s) for s in ("vanilla", "joint", "gsm", "dgsm")]
    runs[2]["seconds_per_epoch"] = [1.0, 2.0, 3.0]
    runs[3]["seconds_per_epoch"] = [0.5, 1.0, 1.5]
    runs[2]["memory_samples_used"] = [0, 3500, 3500]
    runs[3]["memory_samples_used"] = [0, 3500, 1750]
    runs.append(make_metrics(["a", "b"], "vanilla"))
    report = write_compare_report(runs, tmp_path)
    text = report.read_text()
    assert_readable_png(tmp_path / "compare.png")
    stream = section(text, "a → b → c")
    rows = {row[0]: row for row in table_rows(stream)}
    assert list(rows) == ["vanilla", "joint", "gsm", "dgsm"]
    cv_ade, cv_fde = (sum(runs[3][k]) / 3 for k in ("cv_ade", "cv_fde"))
    assert rows["dgsm"][1:12] == [
        f"{runs[3]['avg_ade']:.3f}",
        f"{cv_ade:.3f}",
        f"{runs[3]['avg_ade'] / cv_ade:.2f}x",
        f"{runs[3]['avg_fde']:.3f}",
        f"{cv_fde:.3f}",
        *(f"{runs[3][k]:.3f}" for k in ("avg_min_ade", "avg_min_fde")),
        f"{runs[3]['bwt']:+.3f}",
        "1.00",
        "5250",
        f"{sum(runs[3]['train_seconds']):.2f}",
    ]
    assert "D-GSM / GSM: time per epoch 0.50x, memory samples 0.75x." in stream
    assert "D-GSM / GSM" not in section(text, "a → b")
    with pytest.raises(SimloopError, match=r"runs\[0\] and runs\[1\] are both gsm on a → b → c"):
        write_compare_report([runs[2], runs[2]], tmp_path)


def test_the_compare_plot_marks_constant_velocity_beside_each_error():
    from matplotlib.collections import LineCollection

    from simloop.report.common import DEFAULT_STYLE
    from simloop.report.experiments import _compare_figure

    runs = [make_metrics(["a", "b", "c"], s) for s in ("vanilla", "gsm")]
    figure = _compare_figure(runs, DEFAULT_STYLE)
    errors = figure.axes[0]
    marks = [c for c in errors.collections if isinstance(c, LineCollection)]
    assert marks[0].get_label() == "constant velocity"
    cv_ade, cv_fde = (sum(runs[0][k]) / 3 for k in ("cv_ade", "cv_fde"))
    heights = [round(float(mark.get_segments()[0][0][1]), 6) for mark in marks]
    assert heights == [round(v, 6) for v in (cv_ade, cv_fde, cv_ade, cv_fde)]
