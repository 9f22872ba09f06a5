import os

# Two XLA host devices so that the simulator can shard its batch over both cores; set before JAX loads.
os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
os.environ.setdefault("JAX_ENABLE_X64", "1")

import numpy as np  # noqa: E402
import pytest  # noqa: E402


@pytest.fixture(scope="session")
def paper_plant():
    import jaxetc

    return jaxetc.donkers2012()


@pytest.fixture(scope="session")
def paper_designs(paper_plant):
    """Our three co-designs of Table I (weights of the paper, time scale 1)."""
    from jaxetc import codesign

    return {w: codesign(paper_plant, w) for w in [(1.0, 1.0, 1.0, 0.0), (1.0, 1.0, 1.0, 1.0), (1.0, 0.0, 0.0, 1e4)]}


def random_plant(rng, n, nu, ny):
    import jaxetc

    while True:
        A = rng.standard_normal((n, n))
        B = rng.standard_normal((n, nu))
        C = rng.standard_normal((ny, n))
        p = jaxetc.Plant(A, B, C)
        try:
            p.check_stabilizable_detectable()
        except jaxetc.NotStabilizableError:
            continue
        return p


@pytest.fixture
def rng():
    return np.random.default_rng(12345)
