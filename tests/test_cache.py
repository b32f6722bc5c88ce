"""The commands' persistent compilation cache: a second process loads the planner that
the first compiled (counted by JAX's own cache events), and ``off`` turns it off."""

import os
import subprocess
import sys
import textwrap

SCRIPT = textwrap.dedent("""
    import sys, jax, numpy as np
    from jax import monitoring
    from taljax import _cache, mppi, models
    events = []
    monitoring.register_event_listener(lambda name, **kw: events.append(name))
    print(_cache.enable(sys.argv[1]))
    # Store whatever compiles, however fast this machine compiles it.
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
    m = models.kinematic()
    cfg = mppi.MPPIConfig(samples=64, horizon=8)
    obs = mppi.observation(np.zeros((64, 64)), [0, 0], [0, 0, 0.06, 0, 0, 0], [1.0, 0.2])
    jax.block_until_ready(mppi.plan(cfg, m, m.init(), mppi.init_state(cfg, jax.random.PRNGKey(0)), obs)[0])
    print(events.count("/jax/compilation_cache/cache_hits"), events.count("/jax/compilation_cache/cache_misses"))
""")


def _run(arg, env=None):
    # Without any cache JAX would take from the environment (the test session sets one,
    # see conftest): only what the command turns on.
    base = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_COMPILATION_CACHE", "JAX_PERSISTENT_CACHE"))}
    r = subprocess.run([sys.executable, "-c", SCRIPT, arg], capture_output=True, text=True, timeout=300,
                       env={**base, **(env or {})})
    assert r.returncode == 0, r.stderr
    where, counts = r.stdout.split("\n")[:2]
    return where, tuple(int(c) for c in counts.split())


def test_a_second_process_loads_the_compiled_planner(tmp_path):
    d = str(tmp_path / "xla")
    where, (hits, misses) = _run(d)
    assert where == d and hits == 0 and misses >= 1
    assert oct(os.stat(d).st_mode & 0o777) == oct(0o700)      # JAX runs what it finds there
    assert os.listdir(d)
    _, (hits2, misses2) = _run(d)
    assert hits2 >= 1 and misses2 == 0


def test_off_disables_it(tmp_path):
    where, (hits, misses) = _run("", env={"TALJAX_COMPILATION_CACHE": "off"})
    assert where == "None" and hits == 0 and misses == 0
