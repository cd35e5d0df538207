"""Result reports: markdown tables and PNG plots from the metrics of continual-learning runs.

Inputs are the metrics dicts (``metrics.json``) that ``dgsm.trainer`` (offline: a
``dgsm.trainer.OfflineMetrics``) and ``simloop.loop`` (online: a ``simloop.metrics.OnlineMetrics``)
write, checked against those types; outputs are files, each report into its own ``out_dir``, PNGs
first and ``report.md`` last, each atomically. One module per report kind:

  * ``common``: style, tables, figures, file writing, line fits and value checks; no file.
  * ``offline``: one offline run: ``write_run_report`` writes ``report.md``,
    ``error_matrix.png``, ``forgetting_vs_wckld.png`` (if measured), ``cost_vs_memory.png``.
  * ``experiments``: Experiments I-III over offline runs: ``report.md`` with
    ``forgetting_vs_wckld.png`` (I), ``memory.png`` (II) or ``compare.png`` (III).
  * ``online``: one online run: ``write_online_report`` writes ``report.md``,
    ``forgetting_curve.png``, ``online_ade.png``, ``memory_per_segment.png`` (where data).
  * ``stress``: online runs per perturbation and strategy: ``report.md``, ``stress.json``,
    ``holdout_ade_<n>_<perturbation>.png`` and ``stress_forgetting.png``.

Units: errors, forgetting and BWT in metres; times in seconds; CKLD in nats; memory in samples.
"""

from simloop.report.common import (
    DEFAULT_STYLE,
    METRICS_FILE,
    REPORT_FILE,
    LineFit,
    ReportStyle,
    fit_line,
    format_table,
    spearman,
)
from simloop.report.experiments import (
    PairForgetting,
    cost_ratios,
    forgetting_pairs,
    memory_per_past_task,
    write_compare_report,
    write_forgetting_report,
    write_memory_report,
)
from simloop.report.offline import load_metrics, past_names, summary_table, write_run_report
from simloop.report.online import (
    check_online_metrics,
    online_summary,
    stress_summary,
    write_online_report,
)
from simloop.report.stress import write_stress_report

__all__ = [
    "DEFAULT_STYLE",
    "METRICS_FILE",
    "REPORT_FILE",
    "LineFit",
    "PairForgetting",
    "ReportStyle",
    "check_online_metrics",
    "cost_ratios",
    "fit_line",
    "forgetting_pairs",
    "format_table",
    "load_metrics",
    "memory_per_past_task",
    "online_summary",
    "past_names",
    "spearman",
    "stress_summary",
    "summary_table",
    "write_compare_report",
    "write_forgetting_report",
    "write_memory_report",
    "write_online_report",
    "write_run_report",
    "write_stress_report",
]
