"""Shared test settings.

Every test runs with one torch intra-op thread: on the 2-core CI machine more threads only contend
(OpenMP spinning made some tests several times slower), and results do not depend on it.
"""

from __future__ import annotations

import pytest
import torch


@pytest.fixture(autouse=True)
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
