"""What a queued adaptation job carries, typed, and the one way to queue one (the agent, `rgbx
adapt` and `rgbx agent-bench` all enqueue through `enqueue`, so a benchmark times the job the
agent really runs)."""
from __future__ import annotations

from dataclasses import asdict, dataclass, replace

from adapt.config import AgentConfig, JobConfig
from adapt.errors import ConfigError, strict_kwargs

JOB_KIND = "adapt"  # the store's job kind of an adaptation job


@dataclass(frozen=True)
class JobParams:
    """A job's config, the agent's routing it is judged against (the fallback and the
    unknown-scene set are the gate's rivals), and the scene it refines (None: a new scene)."""

    job: JobConfig
    fallback: str
    unknown_set: str | None
    refine: str | None = None

    @classmethod
    def of(cls, agent: AgentConfig, refine: str | None = None, **job_changes) -> "JobParams":
        """The params an agent with config ``agent`` queues; ``job_changes`` override its JobConfig."""
        return cls(replace(agent.job, **job_changes) if job_changes else agent.job, agent.fallback,
                   agent.unknown_set, refine)

    def to_dict(self) -> dict:
        d = {"job": asdict(self.job), "fallback": self.fallback, "unknown_set": self.unknown_set}
        return d | ({"refine": self.refine} if self.refine else {})

    @classmethod
    def from_dict(cls, d: dict, fallback: str) -> "JobParams":
        """Saved params; ``fallback`` for jobs queued before they carried one."""
        d = strict_kwargs(cls, d, "job params")
        if not isinstance(d.get("fallback", fallback), str):
            raise ConfigError(f"job params: fallback must be a set name, got {d['fallback']!r}")
        return cls(JobConfig.from_dict(d.get("job") or {}), d.get("fallback", fallback), d.get("unknown_set"),
                   d.get("refine"))


def enqueue(store, candidate_id: int, params: JobParams) -> int:
    """Queue an adaptation job for ``candidate_id`` in ``store``; its id."""
    return store.jobs.enqueue(JOB_KIND, candidate_id, params.to_dict())
