"""Training loop of the hybrid image diffusion policy: EMA, AdamW, cosine LR, checkpoints.

Every checkpoint holds, beside the weights, the settings of the observation adapter the
training windows were built with (``obs_adapter``, :mod:`diffpour.dataset.obs_adapter`); the
policy carries it as ``policy.obs_adapter``, for the rollouts and for whoever loads it.

Started by torchrun (or as a Slurm job of several tasks), every rank runs this loop on its
part of each global batch of ``dataloader.batch_size`` x world size samples (see
``data_parallel``); rank 0 alone keeps the EMA, evaluates, logs and writes checkpoints.
"""

from __future__ import annotations

import contextlib
import copy
import itertools
import math
import os
import random
import secrets
import time
import warnings
from typing import Any

import numpy as np
import torch
import tqdm
from diffusers.optimization import get_scheduler
from omegaconf import DictConfig, OmegaConf
from torch.utils.data import DataLoader, Sampler

from diffpour.common import distributed
from diffpour.common.checkpoint import (
    CheckpointError,
    TopKCheckpointManager,
    link_or_copy,
    load_checkpoint,
    remove_stale_tmp_files,
)
from diffpour.common.config import instantiate
from diffpour.common.json_logger import JsonLogger
from diffpour.common.precision import autocast, check_mixed_precision
from diffpour.common.pytorch_util import dict_apply, to_device
from diffpour.dataset.obs_adapter import OBS_ADAPTER_KEY, ObservationAdapter
from diffpour.env_runner.offline_eval import (
    executed_chunk_errors,
    hold_still_dims,
    hold_still_summary,
)
from diffpour.model.common.normalizer import LinearNormalizer
from diffpour.policy.loading import build_policy
from diffpour.workspace import data_parallel
from diffpour.workspace.base_workspace import (
    BaseWorkspace,
    capture_rng_state,
    restore_rng_state,
    seed_everything,
)
from diffpour.workspace.config_util import resolve_device

LOG_FILE = "logs.json.txt"
WANDB_ID_FILE = "wandb_run_id.txt"


def _epoch_seed(seed: int, epoch: int) -> int:
    """Shuffling seed of one epoch: the order never depends on how the run was split."""
    return (int(seed) * 1_000_003 + int(epoch)) % (2**63)


def _seed_worker(worker_id: int) -> None:
    # torch seeds each worker from the loader's generator; numpy and python follow it.
    seed = torch.initial_seed() % 2**32
    np.random.seed(seed)
    random.seed(seed)


class TrainDiffusionUnetHybridWorkspace(BaseWorkspace):
    """``run()`` trains ``cfg.policy`` on ``cfg.task.dataset`` in ``output_dir``."""

    def __init__(self, cfg: DictConfig, output_dir: str | os.PathLike | None = None):
        super().__init__(cfg, output_dir=output_dir)
        self.dist = distributed.init()  # one process unless torchrun or a Slurm job started ranks
        self.mixed_precision = check_mixed_precision(cfg.training.get("mixed_precision", "no"))
        self._configure_torch()  # threads before anything is built
        seed_everything(cfg.training.seed)
        self.model = build_policy(cfg)
        # Replaced by the dataset's own in run(), the one that built the training windows.
        self.model.obs_adapter = ObservationAdapter.from_config(cfg)
        use_ema = cfg.training.use_ema and self.dist.is_main  # only rank 0 evaluates and saves
        self.ema_model = copy.deepcopy(self.model) if use_ema else None
        self.ema = (
            instantiate(cfg.ema, model=self.ema_model)
            if self.ema_model is not None
            else None
        )
        trainable = [p for p in self.model.parameters() if p.requires_grad]
        self.optimizer = instantiate(cfg.optimizer, params=trainable)
        self.lr_scheduler = None  # built in run(): its length depends on the dataset
        self._parallel: data_parallel.DataParallelStep | None = None  # set in run() for ranks
        topk = cfg.checkpoint.topk
        # Its directory is set in run(), once the run directory is known.
        self.topk = TopKCheckpointManager(None, topk.monitor_key, mode=topk.mode, k=topk.k)
        self.epoch = 0
        self.global_step = 0
        self.train_seconds = 0.0  # wall time spent in training epochs, over every resume

    # ----------------------------------------------------------------- checkpoint state
    def state_dict(self) -> dict[str, Any]:
        state = {
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "counters": {"epoch": self.epoch, "global_step": self.global_step,
                         "train_seconds": self.train_seconds},
            "topk": self.topk.state_dict(),
            "rng": capture_rng_state(),
            OBS_ADAPTER_KEY: self.model.obs_adapter.to_dict(),
        }
        if self.lr_scheduler is not None:
            state["lr_scheduler"] = self.lr_scheduler.state_dict()
        if self.ema is not None:
            state["ema_model"] = self.ema_model.state_dict()
            state["ema"] = self.ema.state_dict()
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.model.load_state_dict(state["model"])
        if self.ema is not None:
            if "ema_model" not in state:
                raise CheckpointError("the checkpoint has no EMA weights but training.use_ema=true")
            self.ema_model.load_state_dict(state["ema_model"])
            self.ema.load_state_dict(state["ema"])
        self.optimizer.load_state_dict(state["optimizer"])
        if self.lr_scheduler is not None and "lr_scheduler" in state:
            self.lr_scheduler.load_state_dict(state["lr_scheduler"])
        self.epoch = int(state["counters"]["epoch"])
        self.global_step = int(state["counters"]["global_step"])
        self.train_seconds = float(state["counters"].get("train_seconds", 0.0))
        self.topk.load_state_dict(state["topk"])
        restore_rng_state(state["rng"])

    # ----------------------------------------------------------------------- training
    def _dataloader(
        self, dataset, cfg_loader: DictConfig, generator: torch.Generator | None,
        batch_sampler: Sampler[list[int]] | None = None,
    ):
        kwargs = OmegaConf.to_container(cfg_loader, resolve=True)
        if kwargs.get("num_workers", 0) == 0:
            kwargs["persistent_workers"] = False
        if batch_sampler is not None:  # it does the batching, shuffling and dropping
            for key in ("batch_size", "shuffle", "drop_last", "sampler"):
                kwargs.pop(key, None)
        return DataLoader(
            dataset, generator=generator, worker_init_fn=_seed_worker,
            batch_sampler=batch_sampler, **kwargs
        )

    def _train_dataloader(self, dataset, generator: torch.Generator):
        if not self.dist.enabled:
            return self._dataloader(dataset, self.cfg.dataloader, generator)
        sampler = data_parallel.rank_batch_sampler(dataset, self.cfg.dataloader, generator,
                                                   self.dist)
        return self._dataloader(dataset, self.cfg.dataloader, generator, sampler)

    def _build_dataset(self):
        if not self.dist.enabled:
            return instantiate(self.cfg.task.dataset)
        # Rank 0 first: a simulated task collects its store on first use.
        dataset = instantiate(self.cfg.task.dataset) if self.dist.is_main else None
        distributed.barrier()
        return dataset if dataset is not None else instantiate(self.cfg.task.dataset)

    def _fitted_normalizer(self, dataset) -> LinearNormalizer:
        """Fitted once (by rank 0 under several processes) and shared."""
        if not self.dist.enabled:
            return dataset.get_normalizer()
        state = distributed.broadcast_object(
            dataset.get_normalizer().state_dict() if self.dist.is_main else None
        )
        normalizer = LinearNormalizer()
        normalizer.load_state_dict(state)
        return normalizer

    def _configure_torch(self) -> None:
        training = self.cfg.training
        if training.get("num_threads"):
            torch.set_num_threads(int(training.num_threads))
        interop = training.get("num_interop_threads")
        if interop and torch.get_num_interop_threads() != int(interop):
            try:  # torch allows it only before the process's first inter-op parallel work
                torch.set_num_interop_threads(int(interop))
            except RuntimeError as exc:
                warnings.warn(
                    f"training.num_interop_threads={interop} not applied (this process keeps "
                    f"{torch.get_num_interop_threads()}): {exc}", stacklevel=2,
                )
        if self.cfg.training.deterministic:
            os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
            torch.use_deterministic_algorithms(True)
            torch.backends.cudnn.benchmark = False

    def _start_wandb(self):
        import wandb

        log_cfg = self.cfg.logging
        id_file = self.output_dir / WANDB_ID_FILE
        if id_file.is_file():
            run_id = id_file.read_text().strip()
        else:
            run_id = secrets.token_hex(4)
            id_file.write_text(run_id)
        return wandb.init(
            dir=str(self.output_dir),
            project=log_cfg.project,
            name=log_cfg.name,
            tags=list(log_cfg.tags) if log_cfg.tags else None,
            group=log_cfg.get("group"),
            mode=log_cfg.mode,
            config=OmegaConf.to_container(self.cfg, resolve=True),
            id=run_id,
            resume="allow",
        )

    def _resume_if_possible(self) -> bool:
        latest = self.latest_checkpoint_path
        if not (self.cfg.training.resume and latest.is_file()):
            return False
        checkpoint = load_checkpoint(latest)
        self.load_state_dict(checkpoint.state)
        if self.dist.is_main:
            tqdm.tqdm.write(
                f"Resuming from {latest} (epoch {self.epoch}, global step {self.global_step})"
            )
        return True

    @torch.no_grad()
    def _validation_loss(self, policy, val_loader, device) -> float | None:
        max_steps = self.cfg.training.max_val_steps
        losses = []
        for batch_idx, batch in enumerate(val_loader):
            if max_steps is not None and batch_idx >= max_steps:
                break
            with autocast(self.mixed_precision, device):
                loss = policy.compute_loss(to_device(batch, device))
            losses.append(loss.item())
        return float(np.mean(losses)) if losses else None

    def _sampling_generator(self, device) -> torch.Generator:
        return torch.Generator(device=device).manual_seed(
            _epoch_seed(self.cfg.training.seed, self.epoch)
        )

    # Sampling is always float32 (no autocast): the policy as eval.py and the server run it.
    @torch.no_grad()
    def _sampled_action_mse(self, policy, batch, device) -> float:
        batch = to_device(batch, device)
        result = policy.predict_action(batch["obs"], generator=self._sampling_generator(device))
        return torch.nn.functional.mse_loss(result["action_pred"], batch["action"]).item()

    @torch.no_grad()
    def _val_chunk_errors(self, policy, val_loader, device) -> dict[str, float]:
        """Executed-chunk joint error [rad] on validation batches, against holding still
        (``val_chunk_error``, ``val_hold_still_error``, ``val_chunk_error_vs_hold_still``);
        nothing without validation windows, joint dims or a robot_state observation."""
        joint_dims = hold_still_dims(self.cfg.shape_meta)
        if joint_dims is None:
            return {}
        generator = self._sampling_generator(device)
        chunk_errors, hold_still_errors = [], []
        max_batches = int(self.cfg.training.get("max_sample_batches", 2))
        for batch in itertools.islice(val_loader, max_batches):
            batch = to_device(batch, device)
            executed = policy.predict_action(batch["obs"], generator=generator)["action"]
            chunk, hold_still = executed_chunk_errors(
                executed, batch, policy.n_obs_steps, policy.n_action_steps,
                policy.n_latency_steps, joint_dims,
            )
            chunk_errors.append(chunk)
            hold_still_errors.append(hold_still)
        if not chunk_errors:
            return {}
        summary = hold_still_summary(torch.cat(chunk_errors), torch.cat(hold_still_errors))
        return {f"val_{key}": value for key, value in summary.items()}

    def run(self) -> dict[str, Any]:
        cfg = self.cfg
        main = self.dist.is_main
        device = distributed.rank_device(resolve_device(cfg.training.device))
        self.topk.save_dir = self.checkpoint_dir
        if main:
            self.write_config()
            remove_stale_tmp_files(self.checkpoint_dir)

        # The dataset checks the store against shape_meta before anything trains.
        dataset = self._build_dataset()
        self._use_obs_adapter(getattr(dataset, "obs_adapter", None))
        val_dataset = dataset.get_validation_dataset()
        loader_generator = torch.Generator()
        train_loader = self._train_dataloader(dataset, loader_generator)
        val_loader = self._dataloader(val_dataset, cfg.val_dataloader, None)
        if len(train_loader) == 0:
            ranks = f" per rank, {self.dist.world_size} ranks" if self.dist.enabled else ""
            raise ValueError(
                f"{cfg.task.dataset_path}: no training windows (dataset of {len(dataset)} "
                f"samples, batch size {cfg.dataloader.batch_size}{ranks})"
            )

        steps_per_epoch = len(train_loader)
        if cfg.training.max_train_steps is not None:
            steps_per_epoch = min(steps_per_epoch, int(cfg.training.max_train_steps))
        accumulate = int(cfg.training.gradient_accumulate_every)
        optimizer_steps_per_epoch = math.ceil(steps_per_epoch / accumulate)
        self.lr_scheduler = get_scheduler(
            cfg.training.lr_scheduler,
            optimizer=self.optimizer,
            num_warmup_steps=cfg.training.lr_warmup_steps,
            num_training_steps=optimizer_steps_per_epoch * cfg.training.num_epochs,
        )

        if not self._resume_if_possible():
            normalizer = self._fitted_normalizer(dataset)
            self.model.set_normalizer(normalizer)
            if self.ema_model is not None:
                self.ema_model.set_normalizer(normalizer)

        self.model.to(device)
        if self.ema_model is not None:
            self.ema_model.to(device)
        _optimizer_to(self.optimizer, device)
        if self.dist.enabled:
            self._parallel = data_parallel.DataParallelStep(self.model, device,
                                                            self.mixed_precision)

        # Setting up the runner and wandb must not shift the random streams of a resumed run.
        # Only rank 0 evaluates and logs.
        rng_state = capture_rng_state()
        env_runner = json_logger = wandb_run = None
        if main:
            env_runner = instantiate(cfg.task.env_runner, output_dir=str(self.output_dir))
            json_logger = JsonLogger(self.output_dir / LOG_FILE)
            json_logger.truncate_after(self.global_step - 1)
            wandb_run = self._start_wandb()
        restore_rng_state(rng_state)
        distributed.sync_rng_from_main(device)  # a resumed rank restored rank 0's streams too
        if self.epoch >= cfg.training.num_epochs and main:
            tqdm.tqdm.write(f"{self.output_dir}: all {self.epoch} epochs are done already")
        last_log: dict[str, Any] = {}
        epochs_this_run = 0
        try:
            with json_logger if json_logger is not None else contextlib.nullcontext():
                while self._stop_reason(epochs_this_run) is None:
                    minutes_before = self.train_seconds / 60.0
                    last_log = self._train_epoch(
                        train_loader, val_loader, loader_generator, steps_per_epoch,
                        accumulate, env_runner, device, json_logger, wandb_run,
                    )
                    epochs_this_run += 1
                    snapshot = self._snapshot_due(minutes_before)
                    stopping = self._stop_reason(epochs_this_run) is not None
                    if not main:
                        continue
                    if self.epoch % cfg.training.checkpoint_every == 0 or stopping or snapshot:
                        self._checkpoint(last_log)
                    if snapshot:
                        link_or_copy(self.latest_checkpoint_path, self.checkpoint_dir / snapshot)
        finally:
            if wandb_run is not None:
                wandb_run.finish()
        distributed.barrier()  # the ranks leave together, once rank 0's last checkpoint is written
        if self._stop_reason(epochs_this_run) == "budget" and main:
            tqdm.tqdm.write(f"{self.output_dir}: training budget of "
                            f"{cfg.training.max_train_minutes} minutes spent "
                            f"({self.train_seconds / 60:.1f})")
        return last_log

    def _use_obs_adapter(self, adapter: ObservationAdapter | None) -> None:
        """The policies observe as the dataset's windows were built (a dataset without an
        adapter keeps the one of the config)."""
        if adapter is None:
            return
        for policy in (self.model, self.ema_model):
            if policy is not None:
                policy.obs_adapter = adapter

    def _stop_reason(self, epochs_this_run: int) -> str | None:
        """Why training stops now ("done", "epochs_per_run", "budget"), or None."""
        training = self.cfg.training
        if self.epoch >= training.num_epochs:
            return "done"
        per_run = training.max_epochs_per_run
        if per_run is not None and epochs_this_run >= per_run:
            return "epochs_per_run"
        minutes = training.get("max_train_minutes")
        if minutes is not None and self.train_seconds >= 60.0 * minutes:
            return "budget"
        return None

    def _snapshot_due(self, minutes_before: float) -> str | None:
        """The snapshot file name when the last epoch carried the training time across a
        multiple of ``checkpoint.snapshot_every_minutes`` (the points of a learning curve
        against training minutes: ``snapshot_min=0030.ckpt``), else None."""
        every = self.cfg.checkpoint.get("snapshot_every_minutes")
        if not every:
            return None
        minutes = self.train_seconds / 60.0
        if math.floor(minutes / every) <= math.floor(minutes_before / every):
            return None
        return f"snapshot_min={int(math.floor(minutes / every) * every):04d}.ckpt"

    def _train_epoch(
        self, train_loader, val_loader, loader_generator, steps_per_epoch, accumulate,
        env_runner, device, json_logger, wandb_run,
    ) -> dict[str, Any]:
        cfg = self.cfg
        epoch_start = time.perf_counter()
        loader_generator.manual_seed(_epoch_seed(cfg.training.seed, self.epoch))
        self.model.train()
        losses = []
        sampling_batch = None
        step_log: dict[str, Any] = {}
        pending = 0  # batches whose gradients wait for the optimizer
        with tqdm.tqdm(
            train_loader, total=steps_per_epoch, desc=f"Training epoch {self.epoch}",
            leave=False, mininterval=cfg.training.tqdm_interval_sec,
            disable=not self.dist.is_main,
        ) as bar:
            for batch_idx, batch in enumerate(bar):
                if batch_idx >= steps_per_epoch:
                    break
                if sampling_batch is None and self._parallel is None:
                    sampling_batch = dict_apply(batch, lambda t: t.clone())
                last_batch = batch_idx == steps_per_epoch - 1
                step_now = pending + 1 == accumulate or last_batch
                if self._parallel is None:
                    # Forward and loss in the configured precision; backward outside autocast.
                    with autocast(self.mixed_precision, device):
                        loss = self.model.compute_loss(to_device(batch, device))
                    (loss / accumulate).backward()
                else:
                    shard = train_loader.batch_sampler.shards[batch_idx]
                    loss = self._parallel.backward(to_device(batch, device), shard, accumulate,
                                                   sync=step_now)
                pending += 1
                if step_now:
                    self._optimizer_step()
                    pending = 0
                loss_value = loss.item()
                losses.append(loss_value)
                lr = self.lr_scheduler.get_last_lr()[0]
                bar.set_postfix(loss=f"{loss_value:.4f}", lr=f"{lr:.2e}", refresh=False)
                step_log = {
                    "train_loss": loss_value,
                    "global_step": self.global_step,
                    "epoch": self.epoch,
                    "lr": lr,
                }
                if not last_batch:
                    self._log(step_log, json_logger, wandb_run)
                    self.global_step += 1

        step_log["train_loss"] = float(np.mean(losses))
        if self.dist.is_main:
            step_log.update(self._evaluate(sampling_batch, train_loader, val_loader, env_runner,
                                           device))
        self.model.train()
        self.train_seconds += time.perf_counter() - epoch_start
        if self.dist.enabled:  # rank 0's clock decides the time budget and snapshots
            self.train_seconds = distributed.broadcast_object(self.train_seconds)
            distributed.sync_rng_from_main(device)
        step_log["train_minutes"] = self.train_seconds / 60.0
        self._log(step_log, json_logger, wandb_run)
        self.global_step += 1
        self.epoch += 1
        return step_log

    def _evaluate(
        self, sampling_batch, train_loader, val_loader, env_runner, device
    ) -> dict[str, Any]:
        """What is due at the end of this epoch: rollouts, validation loss, sampled actions
        (on the epoch's first batch; a rank's batch is part of it, so it is loaded whole)."""
        cfg = self.cfg
        step_log: dict[str, Any] = {}
        policy = self.ema_model if self.ema_model is not None else self.model
        policy.eval()
        epoch_number = self.epoch + 1
        if epoch_number % cfg.training.rollout_every == 0:
            step_log.update(env_runner.run(policy))
        if epoch_number % cfg.training.val_every == 0:
            val_loss = self._validation_loss(policy, val_loader, device)
            if val_loss is not None:
                step_log["val_loss"] = val_loss
        if epoch_number % cfg.training.sample_every == 0:
            if sampling_batch is None:
                sampling_batch = data_parallel.first_global_batch(train_loader)
            step_log["train_action_mse_error"] = self._sampled_action_mse(
                policy, sampling_batch, device
            )
            step_log.update(self._val_chunk_errors(policy, val_loader, device))
        return step_log

    def _optimizer_step(self) -> None:
        max_norm = self.cfg.training.max_grad_norm
        if max_norm is not None:
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), max_norm)
        self.optimizer.step()
        self.optimizer.zero_grad(set_to_none=True)
        self.lr_scheduler.step()
        if self.ema is not None:
            self.ema.step(self.model)

    @staticmethod
    def _log(step_log, json_logger, wandb_run) -> None:
        if json_logger is None:  # a rank other than 0
            return
        json_logger.log(step_log)
        wandb_run.log(step_log, step=step_log["global_step"])

    def _checkpoint(self, metrics: dict[str, Any]) -> None:
        new_name, evicted = self.topk.propose(self.epoch, metrics)
        latest = self.save_checkpoint()
        self.topk.commit(latest, new_name, evicted)


def _optimizer_to(optimizer: torch.optim.Optimizer, device: torch.device) -> None:
    """Move optimizer state (restored on the CPU) next to its parameters."""
    for state in optimizer.state.values():
        for key, value in state.items():
            if torch.is_tensor(value) and key != "step":
                state[key] = value.to(device)
