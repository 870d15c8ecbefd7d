"""Data-parallel parts in one process: ranks from torchrun's variables, per-rank batches of
one process's batches, the shared random draws, a split batch's loss and gradients."""

import math
import sys

import pytest
import torch
from launch_helpers import compose_train_config, tiny_overrides
from torch.utils.data import DataLoader, RandomSampler

from diffpour.common import batch_shard
from diffpour.common.config import instantiate
from diffpour.common.distributed import DistInfo, info_from_env
from diffpour.common.rank_sampler import RankBatchSampler, split_rows
from diffpour.policy.loading import build_policy
from diffpour.workspace.launchers import check_command_line


def test_ranks_come_from_torchruns_variables_and_bad_ones_are_named():
    assert info_from_env({}) == DistInfo() and not DistInfo().enabled
    assert info_from_env({"WORLD_SIZE": "1"}) == DistInfo()
    info = info_from_env({"RANK": "3", "WORLD_SIZE": "4", "LOCAL_RANK": "1",
                          "LOCAL_WORLD_SIZE": "2"})
    assert (info.rank, info.world_size, info.local_rank, info.local_world_size) == (3, 4, 1, 2)
    assert info.enabled and not info.is_main
    bad = [
        ({"WORLD_SIZE": "two"}, "WORLD_SIZE='two' is not an integer"),
        ({"WORLD_SIZE": "2"}, "RANK is not set"),
        ({"WORLD_SIZE": "2", "RANK": "2"}, r"RANK=2 is outside \[0, WORLD_SIZE=2\)"),
        ({"WORLD_SIZE": "3", "RANK": "0", "LOCAL_WORLD_SIZE": "2"},
         "WORLD_SIZE=3 is not a multiple of LOCAL_WORLD_SIZE=2"),
    ]
    for env, message in bad:
        with pytest.raises(ValueError, match=message):
            info_from_env(env)


@pytest.mark.parametrize("n", [32, 21, 17])  # full batches; a last batch of 5; of 1
def test_rank_batches_are_blocks_of_one_processes_batches(n):
    dataset = torch.arange(n)
    single = list(DataLoader(dataset, batch_size=8, shuffle=True,
                             generator=torch.Generator().manual_seed(7)))
    ranks = []
    for rank in range(2):
        generator = torch.Generator().manual_seed(7)
        sampler = RankBatchSampler(RandomSampler(dataset, generator=generator), 4, rank, 2)
        ranks.append((list(DataLoader(dataset, batch_sampler=sampler, generator=generator)),
                      sampler.shards))
    assert len(ranks[0][0]) == len(ranks[1][0]) == len(single) == math.ceil(n / 8)
    for k, batch in enumerate(single):
        parts = [(ranks[r][0][k], ranks[r][1][k]) for r in range(2)]  # (indices, shard)
        assert torch.equal(torch.cat([p for p, s in parts if s.weight]), batch)
        # The ranks' mean of weighted means (what DDP averages) is the global batch's mean.
        values = batch.double() ** 2
        ranks_mean = sum(s.weight * (p.double() ** 2).mean() for p, s in parts) / 2
        assert ranks_mean.item() == pytest.approx(values.mean().item())
    assert split_rows(1, 1, 2).weight == 0.0, "a rank without rows of a short batch"
    dropped = RankBatchSampler(RandomSampler(dataset), 4, 0, 2, drop_last=True)
    assert len(dropped) == len(list(dropped)) == n // 8


def test_a_shard_draws_its_rows_of_the_global_draws_and_keeps_the_stream_in_step():
    torch.manual_seed(5)
    noise, steps, crops = torch.randn(8, 3, 2), torch.randint(0, 100, (8,)), torch.randint(
        0, 9, (24,))
    after = torch.rand(1)
    for lo, hi in [(0, 4), (4, 8)]:
        torch.manual_seed(5)
        with batch_shard.drawing_for(batch_shard.Shard(lo, hi, 8, 1.0)):
            assert torch.equal(batch_shard.randn((hi - lo, 3, 2)), noise[lo:hi])
            assert torch.equal(batch_shard.randint(0, 100, (hi - lo,)), steps[lo:hi])
            # One draw per frame: 3 observation steps per sample.
            assert torch.equal(batch_shard.randint(0, 9, (3 * (hi - lo),)), crops[3 * lo:3 * hi])
        assert torch.equal(torch.rand(1), after), "every rank's stream moves as one process's"
    torch.manual_seed(5)
    assert torch.equal(batch_shard.randn((8, 3, 2)), noise), "outside a shard: torch's draw"
    with batch_shard.drawing_for(batch_shard.Shard(0, 4, 8, 1.0)):
        with pytest.raises(ValueError, match="a draw of 6 rows does not fit a shard of 4"):
            batch_shard.randn((6, 2))


def test_a_split_batch_has_the_loss_and_gradients_of_the_whole(synthetic_store, one_torch_thread):
    path = synthetic_store(seed=2, n_episodes=2, episode_length=16)
    cfg = compose_train_config(*tiny_overrides(path))
    torch.manual_seed(0)
    policy = build_policy(cfg).train()  # random crops too
    dataset = instantiate(cfg.task.dataset)
    policy.set_normalizer(dataset.get_normalizer())
    batch = next(iter(DataLoader(dataset, batch_size=6, shuffle=False)))

    def loss_and_grads(rows=None, shard=None):
        policy.zero_grad()
        torch.manual_seed(1)
        part = batch if rows is None else {
            "obs": {k: v[rows] for k, v in batch["obs"].items()}, "action": batch["action"][rows]}
        if shard is None:
            loss = policy.compute_loss(part)
        else:
            with batch_shard.drawing_for(shard):
                loss = policy.compute_loss(part) * shard.weight
        loss.backward()
        return loss.item(), [p.grad.clone() for p in policy.parameters() if p.requires_grad]

    whole_loss, whole_grads = loss_and_grads()
    shards = [split_rows(6, rank, 2) for rank in range(2)]  # rows 0-2 and 3-5 (weights 1)
    parts = [loss_and_grads(slice(s.lo, s.hi), s) for s in shards]
    assert sum(loss for loss, _ in parts) / 2 == pytest.approx(whole_loss, rel=1e-5)
    for whole, *split in zip(whole_grads, *(grads for _, grads in parts), strict=True):
        torch.testing.assert_close(sum(split) / 2, whole, rtol=1e-4, atol=1e-6)
    # Without the shared draws each half gets the noise of rows 0-2: another loss.
    independent = [loss_and_grads(slice(s.lo, s.hi))[0] for s in shards]
    assert sum(independent) / 2 != pytest.approx(whole_loss, rel=1e-3)


def test_a_sweep_under_torchrun_and_a_missing_launcher_plugin_are_refused(monkeypatch):
    with pytest.raises(SystemExit, match=r"train.py -m under torchrun \(WORLD_SIZE=2\)"):
        check_command_line(["-m", "obs=single_view,multi_view"], {"WORLD_SIZE": "2"})
    check_command_line(["-m", "obs=single_view,multi_view"], {})
    check_command_line(["-m", "hydra/launcher=slurm"], {})  # the plugin is installed here
    check_command_line(["-m", "hydra/launcher=local_parallel"], {})
    monkeypatch.setitem(sys.modules, "hydra_plugins.hydra_submitit_launcher", None)
    with pytest.raises(SystemExit, match="hydra/launcher=slurm needs the Hydra plugin "
                       "hydra-submitit-launcher, which is not installed: pip install"):
        check_command_line(["-m", "hydra/launcher=slurm"], {})
