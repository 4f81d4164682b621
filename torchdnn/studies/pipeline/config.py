"""The config rules of the ``pipeline`` and ``gradient-identification`` experiments (beside
the runner's rules by key name)."""

from __future__ import annotations

from torchdnn.runner.schema_rules import Cross, Rule, choices_of
from torchdnn.runner.schema_tables import GE0, GT0, INT_GE0, INT_GE1, whole_steps

PIPELINE_RULES = {
    "n_trajectories": INT_GE1, "horizon": GT0, "model": Rule(choices=("multilayer", "dnn")),
    "k": INT_GE1, "V_scale": GE0, "lr": GT0, "max_epochs": INT_GE1, "patience": INT_GE0,
    "scheduler": Rule(choices=("none", "cosine", "plateau")), "mlp_lr": GT0,
    "mlp_epochs": INT_GE1, "mlp_patience": INT_GE0,
    "mlp_scheduler": Rule(choices=("none", "cosine", "plateau")), "mlp_hidden": INT_GE1,
    "mlp_batch_size": INT_GE1, "mlp_depth": INT_GE1, "window": INT_GE1, "stride": INT_GE1,
    "batch_size": INT_GE1, "sigma_b": GT0, "mode": Rule(choices=("free-run", "series-parallel")),
    "precision": Rule(choices=choices_of("torchdnn.training.settings", "PRECISIONS")),
    "accelerator": Rule(choices=choices_of("torchdnn.training.settings", "ACCELERATORS")),
    # [] = no baselines: an explicit, visible choice (not a silent default)
    "baselines": Rule(choices=choices_of("torchdnn.training.settings", "BASELINES"), unique=True),
    "adapt_t_end": GT0, "adapt_dt": GT0, "track_t_end": GT0, "track_dt": GT0,
    "track_transient": GE0, "track_radius": GT0, "track_x0": Rule(free_shape=True),
    "track_K1": GT0, "track_R": GT0, "track_Lambda": GT0, "track_Q": GT0,
    "track_pid_Kp": GE0, "track_pid_Ki": GE0, "resume": Rule(nullable=True, type=str),
    "recipe": Rule(type=str), "parallel_baselines": Rule(choices=(True, False)),
}
PIPELINE_CROSS = (
    Cross(("adapt_t_end", "adapt_dt"), lambda c: whole_steps(c["adapt_t_end"], c["adapt_dt"]),
          "adapt_t_end a whole number of steps adapt_dt"),
    Cross(("track_t_end", "track_dt"), lambda c: whole_steps(c["track_t_end"], c["track_dt"]),
          "track_t_end a whole number of steps track_dt"),
    Cross(("adapt_dt", "adapt_t_end"), lambda c: c["adapt_dt"] <= c["adapt_t_end"],
          "adapt_dt <= adapt_t_end"),
    Cross(("track_dt", "track_t_end"), lambda c: c["track_dt"] <= c["track_t_end"],
          "track_dt <= track_t_end"),
    Cross(("track_transient", "track_t_end"),
          lambda c: c["track_transient"] < c["track_t_end"], "track_transient < track_t_end"),
)
