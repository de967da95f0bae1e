"""bench/devprof.py: device events grouped by name, per call, largest first."""

import jax.numpy as jnp
from scripts import load_script  # tests/scripts.py


def load_devprof():
    return load_script("bench/devprof.py", "bench_devprof")


def test_summary_groups_stream_events_per_call():
    dp = load_devprof()
    events = [
        ("Stream #7(Compute)", "fusion_1", 3000.0),
        ("Stream #7(Compute)", "fusion_1", 3000.0),
        ("Stream #7(Compute)", "sort_2", 10000.0),
        ("Stream #8(MemcpyD2H)", "memcpy", 2000.0),
        ("XLA Ops", "fusion_1", 6000.0),  # the same time under another line: not counted
    ]
    text = dp.summarise(events, repeats=2, wall=20e-6)
    lines = [ln for ln in text.splitlines() if ln.startswith("| `")]
    assert [ln.split("`")[1] for ln in lines] == ["sort_2", "fusion_1", "memcpy"]
    assert "| `sort_2` | 0.5 | 5.0 | 55.6% |" in lines[0]
    assert "| `fusion_1` | 1 | 3.0 | 33.3% |" in lines[1]
    assert "9.0 us busy per call, wall 20.0 us per call" in text
    assert "(traced; busy / wall 45%)" in text
    short = dp.summarise(events, repeats=2, wall=20e-6, top=1)
    assert "| 2 other names | 1.5 | 4.0 | 44.4% |" in short


def test_cpu_trace_has_no_device_events_and_says_so():
    dp = load_devprof()
    calls = []

    def fn():
        calls.append(1)
        return jnp.arange(4.0).sum()

    text = dp.device_profile(fn, repeats=2)
    assert len(calls) == 3  # one warm-up call, then the traced ones
    assert "no device stream events" in text
