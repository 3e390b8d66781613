import pytest
import torch

from learning.toy_env import ToyCompliance


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


@pytest.fixture
def toy_env_fn():
    return lambda: ToyCompliance()


def toy_maker(assembly, gains):
    """runs.EnvMaker for the toy env (stiffness from the object's depth so objects differ)."""
    return lambda: ToyCompliance(stiffness=[1.0 + assembly.depth_m * 10] * 6)
