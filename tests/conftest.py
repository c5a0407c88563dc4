"""Shared fixtures: problems with known answers and the list of backends."""

import pytest

from formulations import ronsse2010 as R


@pytest.fixture(scope="session")
def problem_g7():
    return R.build("g7")


@pytest.fixture(scope="session")
def problem_g1():
    return R.build("g1")
