"""Shared test settings: one torch thread (the suite runs beside other jobs on 2 cores), Pyro validation on."""

from __future__ import annotations

import os

import pyro
import pytest
import torch

os.environ.setdefault("RAY_AUTH_MODE", "disabled")
os.environ.setdefault("DECONF_SMOKE", "1")


@pytest.fixture(autouse=True, scope="session")
def _one_thread_and_validation():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    pyro.enable_validation(True)
    yield
    torch.set_num_threads(threads)
