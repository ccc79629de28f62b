"""training.malloc: glibc's thresholds fixed so freed tensors are reused, not re-faulted."""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
from pathlib import Path

import pytest

from training import malloc

ROOT = Path(__file__).resolve().parents[1]
GLIBC = platform.system() == "Linux" and platform.libc_ver()[0] == "glibc"


@pytest.fixture
def fresh(monkeypatch):
    """tune_malloc as in a new process (its answer is cached per process), with no allocator
    choice of the user's in the environment."""
    monkeypatch.setattr(malloc, "_applied", None)
    for k in (malloc.ENV, "LD_PRELOAD", "MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_", "GLIBC_TUNABLES"):
        monkeypatch.delenv(k, raising=False)
    return monkeypatch


@pytest.mark.parametrize(("env", "value", "expect"), [
    (malloc.ENV, "0", "off"),
    ("LD_PRELOAD", "/usr/lib/x86_64-linux-gnu/libjemalloc.so.2", "user allocator"),
    ("LD_PRELOAD", "libtcmalloc_minimal.so.4", "user allocator"),
    ("MALLOC_TRIM_THRESHOLD_", "1000000", "user thresholds"),
    ("GLIBC_TUNABLES", "glibc.malloc.mmap_threshold=1000000", "user thresholds"),
])
def test_the_users_choice_is_left_alone(fresh, env, value, expect):
    fresh.setenv(env, value)
    assert malloc.tune_malloc() == expect
    assert malloc.tune_malloc() == expect  # cached: the first answer holds for the process


def test_bad_settings_are_errors_that_name_them(fresh):
    fresh.setenv(malloc.ENV, "yes")
    with pytest.raises(ValueError, match="JAM_MALLOC_TUNING='yes'"):
        malloc.tune_malloc()
    fresh.delenv(malloc.ENV)
    for bad in (0, -5, 2 ** 31, 1.5, True):
        with pytest.raises(ValueError, match="trim_threshold"):
            malloc.tune_malloc(trim_threshold=bad)
    with pytest.raises(ValueError, match="mmap_threshold"):
        malloc.tune_malloc(mmap_threshold="32M")
    assert malloc._applied is None  # nothing was decided by a failed call


def test_jam_reports_a_bad_setting_in_one_line(fresh, capsys):
    from training.cli import main

    fresh.setenv(malloc.ENV, "2")
    assert main(["dataset", "stats", "/nonexistent"]) == 2
    err = capsys.readouterr().err
    assert "JAM_MALLOC_TUNING='2'" in err and "Traceback" not in err


def test_other_c_libraries_are_left_alone(fresh):
    fresh.setattr(malloc.platform, "libc_ver", lambda: ("", ""))  # e.g. musl
    assert malloc.tune_malloc() == "not glibc"


@pytest.mark.skipif(not GLIBC, reason="glibc only")
def test_tuned_here_once(fresh):
    assert malloc.tune_malloc() == "tuned"
    assert malloc.tune_malloc() == "tuned"
    with pytest.raises(ValueError, match="already tuned with mmap_threshold=33554432"):
        malloc.tune_malloc(trim_threshold=1 << 20)


# A fresh process allocates and frees a 6 MB tensor (a batch's float raster) 100 times to settle its
# heap, then 100 times more, counting its minor page faults. glibc's mmap threshold is pinned at
# 128 KiB in the untuned case's environment, so that it faults every time, as some fresh processes
# did with glibc's adaptive defaults (the others re-faulted in 5-15% of the iterations, for good).
_PROBE = """
import json, resource, sys, torch
from training.malloc import tune_malloc
state = tune_malloc()
x = torch.ones(16, 9, 100, 100)
for _ in range(100):
    (x * 2.0).sum()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(100):
    (x * 2.0).sum()
print(json.dumps({"state": state, "faults": resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before}))
"""


def _probe(**env) -> dict:
    mine = (malloc.ENV, "LD_PRELOAD", "MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_", "GLIBC_TUNABLES")
    full = {k: v for k, v in os.environ.items() if k not in mine} | env
    out = subprocess.run([sys.executable, "-c", _PROBE], cwd=ROOT, env=full, capture_output=True, text=True,
                         check=True, timeout=120)
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(not GLIBC, reason="glibc only")
def test_freed_tensors_are_reused_not_refaulted():
    pages = 16 * 9 * 100 * 100 * 4 // 4096  # ~1,400 pages per allocation
    # the user's pinned threshold is left alone: it faults on every allocation
    untuned = _probe(MALLOC_MMAP_THRESHOLD_="131072")
    assert untuned["state"] == "user thresholds" and untuned["faults"] > 90 * pages
    # tuned (the environment then holds no threshold of the user's): the heap serves them again
    tuned = _probe()
    assert tuned["state"] == "tuned" and tuned["faults"] < 2 * pages, tuned
