"""``python -m bench gem``'s step costs: a constrained step against a plain one on as many
samples, D-GSM's step against GSM's, and the GSM epoch, on a small memory."""

from bench import gem


def test_step_costs_compare_a_constrained_step_with_a_plain_one_on_as_many_samples():
    figures = gem.step_costs(repeats=2, dgsm_memory=[40, 20, 0], m_cl=90, epoch_samples=256)
    assert figures["constrained_step_efficiency"] == round(
        figures["constrained_step_seconds"] / figures["plain_step_seconds"], 3
    )
    assert figures["constrained_step_seconds"] > 0 and figures["plain_step_seconds"] > 0
    assert figures["dgsm_gsm_sample_ratio"] == round((128 + 60) / (128 + 90), 4)
    assert figures["dgsm_gsm_step_time_ratio"] > 0
    assert set(figures["gsm_epoch_seconds"]) == {"fp32", "bf16"}
    assert all(seconds > 0 for seconds in figures["gsm_epoch_seconds"].values())
