"""What the HPARAMS tab shows: the hyperparameters that tell runs apart, and the headline metrics.

TensorBoard's HPARAMS table takes its columns from an *experiment* summary (the first it finds under the logdir)
and shows the first five hyperparameters (those marked as differing first) and the first five metrics ticked.
Without one it would build the columns itself: every config field, alphabetically (actuator_noise, batch, ...),
and every scalar tag as a metric, with ``world/speed`` far off-screen.

So every run of this version writes the same experiment summary, whatever the experiment: the columns
:func:`columns` (``experiment``, ``variant``, ``seed``, ``member`` marked as differing, then every config field of
every registered experiment) and the metrics :data:`HEADLINE` in their order. Whichever run TensorBoard finds
first, the table is the same, and runs of several experiments in one logdir keep their columns. A session
(one run or one variant) writes only the values that tell it apart (:func:`session_values`): its experiment,
variant, seed, member and grid values, and its experiment's own knobs (the config's ``MEMBER_FIELDS``: rates,
dampings, τ, κ, world parameters, and the body).
"""

from __future__ import annotations

import functools

from pitorch.train.config import to_dict
from pitorch.train.experiments import EXPERIMENTS

HEADLINE = ("world/speed", "info/pi_estimate", "world/coverage", "controller/phi", "world/upright",
            "controller/max_normality", "info/pi_true", "controller/normality", "world/joint_amplitude",
            "controller/spectral_radius", "controller/c", "model/prediction_error")
"""The metrics of the HPARAMS table, in the order of its columns (the first five are shown)."""

IDENTITY = ("experiment", "variant", "seed", "member", "env_id")
"""The hyperparameters that tell every run apart, marked as differing so that the table shows them first."""

KNOBS = ("env_id",)   # the body
"""Config fields written for every session that has them, beside its experiment's ``MEMBER_FIELDS``."""


def _value(v):
    return ",".join(map(str, v)) if isinstance(v, (tuple, list)) else v


@functools.cache
def columns() -> tuple[tuple[str, str], ...]:
    """(name, type) of every hyperparameter column: :data:`IDENTITY`, then the config fields of all experiments
    in alphabetical order; type is ``"str"``, ``"float"`` or ``"bool"`` as the field's default is."""
    kinds: dict[str, str] = {"experiment": "str", "variant": "str", "seed": "float", "member": "str", "env_id": "str"}
    for exp in EXPERIMENTS.values():
        for name, default in to_dict(exp.config()).items():
            default = _value(default)
            kind = "bool" if isinstance(default, bool) else "float" if isinstance(default, (int, float)) else "str"
            kinds.setdefault(name, kind)
    rest = sorted(k for k in kinds if k not in IDENTITY)
    return tuple((k, kinds[k]) for k in (*IDENTITY, *rest))


def session_values(experiment: str, cfg, variant: str, member: str = "", overrides: dict | None = None) -> dict:
    """The hyperparameters one session (a run, or one variant of it) writes: what tells it apart."""
    fields = to_dict(cfg)
    names = (*type(cfg).MEMBER_FIELDS, *KNOBS, *(overrides or {}))
    out = {"experiment": experiment, "variant": variant, "seed": cfg.seed} | ({"member": member} if member else {})
    out |= {k: _value(fields[k]) for k in names if k in fields and k != "seed"}
    return {k: v for k, v in out.items() if isinstance(v, (int, float, str, bool))}


@functools.cache
def experiment_summary():
    """The hparams plugin's experiment summary with :func:`columns` and :data:`HEADLINE`: the same for every run,
    so it is made once (the event file serializes it; nothing writes into it)."""
    from tensorboard.compat.proto.summary_pb2 import Summary, SummaryMetadata
    from tensorboard.plugins.hparams.api_pb2 import DataType, Experiment, HParamInfo, MetricInfo, MetricName
    from tensorboard.plugins.hparams.metadata import EXPERIMENT_TAG, PLUGIN_DATA_VERSION, PLUGIN_NAME
    from tensorboard.plugins.hparams.plugin_data_pb2 import HParamsPluginData

    types = {"str": DataType.DATA_TYPE_STRING, "float": DataType.DATA_TYPE_FLOAT64, "bool": DataType.DATA_TYPE_BOOL}
    infos = [HParamInfo(name=k, type=types[kind], differs=k in IDENTITY) for k, kind in columns()]
    metrics = [MetricInfo(name=MetricName(tag=t)) for t in HEADLINE]
    content = HParamsPluginData(experiment=Experiment(hparam_infos=infos, metric_infos=metrics),
                                version=PLUGIN_DATA_VERSION)
    meta = SummaryMetadata(plugin_data=SummaryMetadata.PluginData(plugin_name=PLUGIN_NAME,
                                                                  content=content.SerializeToString()))
    return Summary(value=[Summary.Value(tag=EXPERIMENT_TAG, metadata=meta)])

