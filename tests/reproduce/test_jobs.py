"""The worker pool of the reproductions: solo jobs first, here, on their own threads."""

import os

import pytest
import torch

from abnet.reproduce._jobs import run_jobs


def _where(job):
    return {"label": job["label"], "pid": os.getpid(), "threads": torch.get_num_threads()}


@pytest.mark.parametrize("workers", [1, 2])
def test_solo_jobs_run_first_in_this_process_on_their_threads(workers):
    before = torch.get_num_threads()
    jobs = [{"label": "a", "threads": 1}, {"label": "big", "threads": 2, "solo": True},
            {"label": "b", "threads": 1}, {"label": "c", "threads": 1, "solo": False}]
    done = list(run_jobs(_where, jobs, workers))
    assert done[0] == {"label": "big", "pid": os.getpid(), "threads": 2}
    assert sorted(d["label"] for d in done[1:]) == ["a", "b", "c"]
    assert all(d["threads"] == 1 for d in done[1:])
    here = [d["pid"] == os.getpid() for d in done[1:]]
    assert all(here) if workers == 1 else not any(here)
    assert torch.get_num_threads() == before  # the solo job's threads do not stay


def test_a_failing_solo_job_restores_the_threads():
    before = torch.get_num_threads()
    with pytest.raises(KeyError):
        list(run_jobs(_where, [{"threads": 2, "solo": True}], 2))
    assert torch.get_num_threads() == before
