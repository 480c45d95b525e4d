import json
import os
import platform
import subprocess
import sys

import pytest

# A 100-head MLP's forward + backward (13 MB activations), its page faults per step counted
# after warm-up, in a fresh process (the allocator's settings are per process).
_STEPS = """
import json, resource, torch
from abnet.nn import StackedMLP
from abnet.train._memory import keep_freed_memory
applied = keep_freed_memory()
torch.manual_seed(0)
mlp = StackedMLP(6, (128, 256, 128), 3, heads=100)
z = torch.randn(128, 6)
def step():
    mlp(z).square().sum().backward()
for _ in range(3):
    step()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(10):
    step()
faults = (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / 10
print(json.dumps({"applied": applied, "faults": faults}))
"""


def _run(env_value):
    env = dict(os.environ, OMP_NUM_THREADS="1")
    env.pop("ABNET_KEEP_FREED_MEMORY", None)
    if env_value is not None:
        env["ABNET_KEEP_FREED_MEMORY"] = env_value
    out = subprocess.run([sys.executable, "-c", _STEPS], env=env, check=True,
                         capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="tunes glibc's allocator only")
def test_freed_blocks_are_reused_instead_of_faulted_in_again():
    tuned, default = _run(None), _run("0")
    assert tuned["applied"] is True and default["applied"] is False
    # glibc's defaults give the 13 MB blocks back to the kernel after every step
    assert default["faults"] > 1000
    assert tuned["faults"] < default["faults"] / 5


def test_fit_applies_it(monkeypatch, toy_hocbf, toy_split):
    from abnet.models import build_policy
    from abnet.train import _loop
    from abnet.train._loop import TrainConfig, fit

    calls = []
    monkeypatch.setattr(_loop, "keep_freed_memory", lambda: calls.append(1) or True)
    policy = build_policy("e2e", toy_hocbf, 2, hidden=(8,))
    fit(policy, toy_split, config=TrainConfig(epochs=1, batch_size=16, progress=False))
    assert calls == [1]
