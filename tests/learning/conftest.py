import pytest
import torch

from learning.toy_env import ToyCompliance


@pytest.fixture(autouse=True)
def _one_thread():
    """Learning tests compare runs step for step: one thread, restored after, so no other test inherits it."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture
def toy_env_fn():
    return lambda: ToyCompliance()


def toy_maker(assembly, gains):
    """runs.EnvMaker for the toy env (stiffness from the object's depth so objects differ)."""
    return lambda: ToyCompliance(stiffness=[1.0 + assembly.depth_m * 10] * 6)
