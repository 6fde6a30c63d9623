import pytest

from pwmctl.params import preset


@pytest.fixture(scope="session")
def thesis():
    return preset("omara1992")
