"""Test-wide settings: one torch thread, so timings and results do not depend on how busy the
two cores are (simulator worker processes run beside the tests)."""

import torch

torch.set_num_threads(1)
