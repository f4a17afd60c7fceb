"""Saved configs are read strictly, as the detector's are: a key this version does not know is
refused with a line naming it, never dropped (a dropped setting changes behaviour silently)."""
from __future__ import annotations

import json

import pytest

from adapt.config import AgentConfig, JobConfig
from adapt.errors import ConfigError
from adapt.novelty.monitor import MonitorConfig
from memory.errors import StoreError
from memory.store import StoreConfig


def test_agent_and_job_configs_round_trip_and_refuse_unknown_keys():
    cfg = AgentConfig(trigger_frames=40, job=JobConfig(labels="pseudo", seed=3))
    assert AgentConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    with pytest.raises(ConfigError, match=r"agent config: unknown keys \['trigger'\]"):
        AgentConfig.from_dict({**cfg.to_dict(), "trigger": 5})
    with pytest.raises(ConfigError, match=r"job config: unknown keys \['lr'\]"):
        AgentConfig.from_dict({**cfg.to_dict(), "job": {"lr": 0.1}})
    with pytest.raises(ConfigError, match="expected an object"):
        JobConfig.from_dict(["gt"])
    assert issubclass(ConfigError, ValueError)  # callers that catch ValueError keep working


def test_store_and_monitor_configs_refuse_unknown_keys():
    assert StoreConfig.from_dict({"reservoir_capacity": 7}).reservoir_capacity == 7
    with pytest.raises(StoreError, match=r"unknown keys \['capacity'\]"):
        StoreConfig.from_dict({"capacity": 7})
    with pytest.raises(ConfigError, match=r"monitor config: unknown keys \['scores'\]"):
        MonitorConfig.from_dict({"scores": "msp"})


def test_an_agent_store_whose_saved_config_has_an_unknown_key_is_refused(agent_world, tmp_path):
    from adapt.agent.runtime import Agent
    from adapt.cli import USER_ERRORS
    from memory.store import Store

    with Store.open(tmp_path / "agent", create=True) as st:
        st.meta_set("agent_config", {**AgentConfig().to_dict(), "future_knob": 1})
    with pytest.raises(ConfigError, match=r"unknown keys \['future_knob'\]"):
        Agent(agent_world.models, tmp_path / "agent", None, adapt="off")
    assert ConfigError in USER_ERRORS  # the CLI prints it as one line, exit 2


def test_job_params_are_the_agents_own_and_round_trip():
    from adapt.job.params import JobParams

    agent = AgentConfig(unknown_set="x-adapter", job=JobConfig(seed=4))
    p = JobParams.of(agent, labels="pseudo")
    assert (p.fallback, p.unknown_set, p.job.labels, p.job.seed, p.refine) == ("agnostic", "x-adapter", "pseudo", 4, None)
    assert agent.job.labels == "gt"  # the agent's config is not changed by the override
    assert JobParams.from_dict(p.to_dict(), "other") == p
    assert JobParams.from_dict({"job": {}}, "agnostic").fallback == "agnostic"  # jobs queued before the field
    assert JobParams.of(agent, refine="new-3").to_dict()["refine"] == "new-3"
    with pytest.raises(ConfigError, match=r"job params: unknown keys \['rivals'\]"):
        JobParams.from_dict({**p.to_dict(), "rivals": 2}, "agnostic")
