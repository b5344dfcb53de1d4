"""What the HPARAMS tab is given (pitorch.train.hparams): the columns every run declares, the values a session
writes, and the TensorBoard command the CLI prints. The tab itself, served by TensorBoard, is checked in
test_tensorboard.py."""

import dataclasses
import sys

from tensorboard.plugins.hparams.metadata import PLUGIN_NAME
from tensorboard.plugins.hparams.plugin_data_pb2 import HParamsPluginData

from pitorch.train.__main__ import tensorboard_command
from pitorch.train.experiments import EXPERIMENTS
from pitorch.train.hparams import HEADLINE, IDENTITY, columns, experiment_summary, session_values


def test_columns_are_identity_first_then_every_config_field_once():
    names = [n for n, _ in columns()]
    assert tuple(names[: len(IDENTITY)]) == IDENTITY
    assert len(names) == len(set(names))
    fields = {f.name for e in EXPERIMENTS.values() for f in dataclasses.fields(e.config)}
    assert fields <= set(names)
    kinds = dict(columns())
    assert kinds["lr"] == "float" and kinds["env_id"] == "str" and kinds["variant"] == "str"


def test_a_body_session_writes_what_tells_it_apart():
    cfg = EXPERIMENTS["swimmer"].config(seed=3)
    got = session_values("swimmer", cfg, "tipi", "lr=0.5,seed=3", {"lr": 0.5, "seed": 3})
    assert got["experiment"] == "swimmer" and got["variant"] == "tipi" and got["seed"] == 3
    assert got["member"] == "lr=0.5,seed=3" and got["env_id"] == "Swimmer-v5"
    assert set(type(cfg).MEMBER_FIELDS) <= set(got)
    assert not {"batch", "log_every", "checkpoint_every", "actuator_noise"} & set(got)


def test_a_single_run_has_no_member_column_value():
    cfg = EXPERIMENTS["sweep"].config()
    got = session_values("sweep", cfg, "phi")
    assert "member" not in got and got["seed"] == cfg.seed and "lr" in got


def test_experiment_summary_declares_the_columns_and_the_headline_metrics():
    (value,) = experiment_summary().value
    assert value.metadata.plugin_data.plugin_name == PLUGIN_NAME
    data = HParamsPluginData.FromString(value.metadata.plugin_data.content)
    infos = data.experiment.hparam_infos
    assert [h.name for h in infos if h.differs] == list(IDENTITY)
    assert [h.name for h in infos] == [n for n, _ in columns()]
    assert [m.name.tag for m in data.experiment.metric_infos] == list(HEADLINE)


def test_the_printed_tensorboard_command_is_the_one_beside_this_python(tmp_path, monkeypatch):
    (tmp_path / "env" / "bin").mkdir(parents=True)
    monkeypatch.setattr(sys, "executable", str(tmp_path / "env" / "bin" / "python"))
    monkeypatch.chdir(tmp_path)
    assert tensorboard_command() == "tensorboard"            # nothing beside this python: the one on PATH
    (tmp_path / "env" / "bin" / "tensorboard").write_text("")
    assert tensorboard_command() == "env/bin/tensorboard"    # a virtual environment's, relative to here
    monkeypatch.chdir(tmp_path / "env")
    assert tensorboard_command() == "bin/tensorboard"
