import pytest
from hypothesis import settings

from pwmctl.params import preset

# No test may depend on timing (a first call compiles, and these machines are shared): hypothesis's per-example
# deadline is off for the whole suite. Speed is measured in benchmarks/.
settings.register_profile("pwmctl", deadline=None)
settings.load_profile("pwmctl")


@pytest.fixture(scope="session")
def thesis():
    return preset("omara1992")
