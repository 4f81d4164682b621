"""The intra-op thread policy: default, environment variable, --threads, one place."""

import pytest
import torch

from torchdnn import threads


@pytest.fixture(autouse=True)
def _restore(monkeypatch):
    n, chosen = torch.get_num_threads(), threads._chosen
    monkeypatch.delenv(threads.ENV, raising=False)
    yield
    torch.set_num_threads(n)
    threads._chosen = chosen


def test_default_env_and_argument_precedence(monkeypatch):
    assert threads.resolve() == threads.DEFAULT == 1
    monkeypatch.setenv(threads.ENV, "3")
    assert threads.resolve() == 3
    assert threads.resolve(2) == 2  # --threads wins over the environment
    monkeypatch.setenv(threads.ENV, " ")
    assert threads.resolve() == 1


@pytest.mark.parametrize("bad", ["-1", "two", "1.5"])
def test_bad_values_name_their_source(monkeypatch, bad):
    monkeypatch.setenv(threads.ENV, bad)
    with pytest.raises(ValueError, match="TORCHDNN_THREADS: expected an integer >= 0"):
        threads.resolve()
    with pytest.raises(ValueError, match="--threads: expected an integer >= 0"):
        threads.resolve(bad)


def test_apply_sets_torch_and_the_block_policy_restores():
    torch.set_num_threads(2)
    assert threads.apply(1) == 1 == torch.get_num_threads()
    torch.set_num_threads(2)
    with threads.policy_threads() as n:
        assert n == 1 == torch.get_num_threads()
    assert torch.get_num_threads() == 2
    before = torch.get_num_threads()
    assert threads.apply(0) == before  # 0: torch's own default is left alone


def test_policy_block_uses_the_applied_count():
    threads.apply(2)
    torch.set_num_threads(1)
    with threads.policy_threads():
        assert torch.get_num_threads() == 2  # the policy's count, not a hard-coded 1
    assert torch.get_num_threads() == 1


def test_cli_threads_option(monkeypatch, capsys):
    from torchdnn.cli import main

    seen = []
    monkeypatch.setattr("torchdnn.cli._cmd_list", lambda args: seen.append(
        torch.get_num_threads()) or 0)
    assert main(["list"]) == 0 and seen == [1]
    monkeypatch.setenv(threads.ENV, "2")
    assert main(["list"]) == 0 and seen[-1] == 2
    assert main(["run", "pipeline", "--threads", "-3"]) == 2
    assert "--threads: expected an integer >= 0" in capsys.readouterr().err
