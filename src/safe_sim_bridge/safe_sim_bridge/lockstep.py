"""The synchronous on-policy protocol's state machines (``docs/protocol.md``), no ROS.

:class:`LockstepSim` owns a :class:`~safe_sim_bridge.vector.VectorEnv` and decides, for every
policy announcement and every incoming action, whether to (re)start an epoch or to step; the
sim node only decodes, calls it and publishes what it returns. :class:`PolicyFollower` is the
sim's choice of the policy in force, :class:`ExecutorCore` the executor's choice of answer and
:class:`EpochAssembly` the learner's assembly of an epoch from transition chunks. The rules:

* every node has an **incarnation** id (random, new at every start) and every epoch try of
  the sim an **attempt** id; observations, actions and chunks carry the learner incarnation,
  policy version and policy digest of the epoch, the attempt and their sender's incarnation;
* a new policy announcement starts an epoch: every env is reset with the epoch's seeds
  (``reset_epoch(version)``, as the offline runner does), a new attempt id is drawn and the
  first observation is issued. An epoch is restarted from that boundary, exactly reproducing
  it, whenever a party restarts: a learner that resumed (same version, same payload), a learner
  that asks for it again (``announce`` counter), or an executor that cannot continue the
  attempt (``resync``);
* an observation carries a sequence number ``seq`` (incremented for every observation issued,
  never reset); an action is applied only if it echoes the last observation's ``seq``,
  identities and CRC; anything else is refused and counted;
* after ``steps_per_epoch / N`` vector steps the epoch is complete: no further observation is
  issued until the next policy version (``steps_per_epoch = 0``: free-running, for deployment);
* transitions are grouped in chunks of ``chunk_steps`` vector steps (the last chunk of an
  epoch may be shorter), each stamped with its first step's ``seq`` and epoch step index.
"""

from __future__ import annotations

import secrets
import zlib
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from acpo_msgs_py.transition import FIELDS
from safe_sim_bridge.episodes import RunningEpisodes
from safe_sim_bridge.vector import VectorEnv


def option(default: Any, help: str, *, low: float | None = None) -> Any:
    """A documented field (same metadata keys as ``acpo_learner.config.option``)."""
    return field(default=default, metadata={"help": help, "low": low, "high": None})


def new_incarnation() -> int:
    """A fresh random id (63 bits, never 0) for a node incarnation or an epoch attempt."""
    return secrets.randbits(63) or 1


def data_crc(values: np.ndarray) -> int:
    """CRC-32 of float32 C-order bytes (equal to ``acpo_msgs_py.codec.data_crc``)."""
    return zlib.crc32(np.ascontiguousarray(values, dtype=np.float32))


@dataclass(frozen=True)
class SimConfig:
    """Parameters of a simulation node (one vector of environments)."""

    task: str = option("SafetyHalfCheetahVelocity-v1", "registered task id")
    num_envs: int = option(8, "number of vectorised environments N in this sim", low=1)
    seed: int = option(0, "run seed (env resets are derived from it and the epoch)", low=0)
    sim_id: int = option(0, "id of this sim in a multi-sim graph (0 .. num_sims-1)", low=0)
    clip_actions: bool = option(True, "clip scaled actions to the env's bounds")
    steps_per_epoch: int = option(
        20_000, "env steps this sim contributes per epoch (0: free-running, no epochs)", low=0
    )
    chunk_steps: int = option(250, "vector steps per transition message", low=1)

    def __post_init__(self) -> None:
        for f in ("num_envs", "chunk_steps"):
            if getattr(self, f) < 1:
                raise ValueError(f"{f} must be at least 1")
        if self.seed < 0 or self.sim_id < 0 or self.steps_per_epoch < 0:
            raise ValueError("seed, sim_id and steps_per_epoch must be non-negative")
        if self.steps_per_epoch % self.num_envs:
            raise ValueError(
                f"steps_per_epoch={self.steps_per_epoch} is not a multiple of "
                f"num_envs={self.num_envs}"
            )


# ------------------------------------------------------------------ shared settings
#: What the learner announces in every policy's metadata, and the sim and executor check.
SETTINGS = ("task", "num_envs", "num_sims", "seed", "steps_per_epoch")


def announced_settings(
    task: str, num_envs: int, num_sims: int, seed: int, steps_per_epoch: int
) -> dict[str, str]:
    """The policy metadata entries of the shared settings (the learner's, all sims)."""
    values = (task, num_envs, num_sims, seed, steps_per_epoch)
    return {f"run/{k}": str(v) for k, v in zip(SETTINGS, values, strict=True)}


def read_settings(metadata: dict[str, str]) -> dict[str, Any] | str:
    """The announced settings, or a one-line reason why the metadata has none."""
    missing = [k for k in SETTINGS if f"run/{k}" not in metadata]
    if missing:
        return f"the policy announces no {', '.join(missing)} (not a learner of this protocol)"
    out: dict[str, Any] = {"task": metadata["run/task"]}
    for key in SETTINGS[1:]:
        text = metadata[f"run/{key}"]
        if not (text.isascii() and text.isdigit()) or len(text) > 18:
            return f"the policy announces {key}={text[:20]!r}, not a non-negative integer"
        out[key] = int(text)
    if out["num_sims"] < 1 or out["num_envs"] % out["num_sims"]:
        return f"the policy announces num_envs={out['num_envs']} for num_sims={out['num_sims']}"
    return out


def sim_mismatches(config: SimConfig, metadata: dict[str, str]) -> list[str]:
    """What in a policy's announced settings contradicts this sim's (empty: they agree)."""
    got = read_settings(metadata)
    if isinstance(got, str):
        return [got]
    k = got["num_sims"]
    problems = []
    if got["task"] != config.task:
        problems.append(f"task: this sim runs {config.task!r}, the learner {got['task']!r}")
    if got["seed"] != config.seed:
        problems.append(f"seed: this sim has {config.seed}, the learner {got['seed']}")
    if got["num_envs"] != config.num_envs * k:
        problems.append(
            f"num_envs: this sim steps {config.num_envs} (x {k} sims = {config.num_envs * k}),"
            f" the learner trains {got['num_envs']}"
        )
    if got["steps_per_epoch"] != config.steps_per_epoch * k:
        problems.append(
            f"steps_per_epoch: this sim has {config.steps_per_epoch} (x {k} sims = "
            f"{config.steps_per_epoch * k}), the learner {got['steps_per_epoch']}"
        )
    if config.sim_id >= k:
        problems.append(f"sim_id: this sim is {config.sim_id}, the learner has sims 0..{k - 1}")
    return problems


def executor_mismatches(steps_per_epoch: int, sim_id: int, metadata: dict[str, str]) -> list[str]:
    """The executor's check of an announcement (``steps_per_epoch`` 0: take the learner's)."""
    got = read_settings(metadata)
    if isinstance(got, str):
        return [got]
    k, problems = got["num_sims"], []
    if steps_per_epoch and steps_per_epoch * k != got["steps_per_epoch"]:
        problems.append(
            f"steps_per_epoch: this executor has {steps_per_epoch} (x {k} sims = "
            f"{steps_per_epoch * k}), the learner {got['steps_per_epoch']}"
        )
    if sim_id >= k:
        problems.append(f"sim_id: this executor serves {sim_id}, the learner has sims 0..{k - 1}")
    return problems


# ------------------------------------------------------------------ the policy in force
class Announcement(NamedTuple):
    """A verified policy message: who announced which payload (``sha256`` hex, ``sha`` its
    60-bit header key), for which version, how many times re-announced, and its metadata."""

    learner: int
    version: int
    sha256: str
    sha: int
    announce: int
    metadata: dict[str, str]

    def describe(self) -> str:
        return f"version {self.version} of learner {self.learner:x}"


class Decision(NamedTuple):
    """What to do with an announcement: ``start`` (the epoch, from its boundary), ``ignore``
    (a repeat), ``refuse`` (implausible: logged and counted), ``mismatch`` (the settings
    disagree: an error), ``defer`` (plausible, but only once the followed learner is gone)."""

    kind: str
    reason: str


class PolicyFollower:
    """The sim's choice of the policy in force (``docs/protocol.md``, "Which policy").

    The sim follows one learner incarnation. From it, the next version starts the next epoch,
    the same version with a higher ``announce`` restarts the epoch, anything else is refused.
    Another incarnation (a restarted learner, or a rogue publisher) is followed only if it
    resumes a version this sim already ran with the identical payload (a resumed learner
    reproduces it bit for bit), or, when it announces the next version of a completed epoch or
    a version this sim never saw, once it is the only policy publisher left.
    """

    def __init__(self, check: Callable[[dict[str, str]], list[str]]) -> None:
        self.check = check
        self.followed: Announcement | None = None
        self.candidate: Announcement | None = None
        self.seen: dict[int, str] = {}  # version -> sha256 of the payload this sim ran

    def offer(self, a: Announcement, complete: bool, sole_publisher: bool) -> Decision:
        problems = self.check(a.metadata)
        if problems:
            return Decision("mismatch", "; ".join(problems))
        f = self.followed
        if f is None:
            return self._follow(a, f"first policy: {a.describe()}")
        if a.learner == f.learner:
            if a.version == f.version:
                if a.sha256 != f.sha256:
                    return Decision("refuse", f"another payload claims {a.describe()}")
                if a.announce > f.announce:
                    return self._follow(a, f"the learner asked for epoch {a.version} again")
                return Decision("ignore", "repeat")
            if a.version == f.version + 1:
                return self._follow(a, f"next epoch: {a.describe()}")
            return Decision("refuse", f"{a.describe()}: that learner is at {f.version}")
        if a.version <= f.version and self.seen.get(a.version) == a.sha256:
            return self._follow(
                a, f"learner restarted ({f.learner:x} -> {a.learner:x}), resumes {a.version}"
            )
        plausible = (a.version == f.version + 1 and complete) or (
            a.version <= f.version and a.version not in self.seen
        )
        if not plausible:
            return Decision(
                "refuse", f"{a.describe()} fits no restart of {f.describe()} (rogue publisher?)"
            )
        if not sole_publisher:
            self.candidate = a
            return Decision(
                "defer", f"{a.describe()}: waiting for learner {f.learner:x}'s writer to go"
            )
        return self._follow(a, f"learner replaced ({f.learner:x} -> {a.learner:x})")

    def retry(self, complete: bool, sole_publisher: bool) -> tuple[Decision, Announcement] | None:
        """Offer the deferred candidate again (the watchdog's tick)."""
        a, self.candidate = self.candidate, None
        return None if a is None else (self.offer(a, complete, sole_publisher), a)

    def _follow(self, a: Announcement, reason: str) -> Decision:
        self.followed, self.candidate = a, None
        self.seen[a.version] = a.sha256
        return Decision("start", reason)


# ------------------------------------------------------------------ the sim
class Observation(NamedTuple):
    obs: np.ndarray  # (N, obs_dim) float32
    seq: int
    policy: int
    step: int  # vector-step index within the epoch
    learner: int
    sha: int
    attempt: int

    def ids(self) -> dict[str, int]:
        return {"learner": self.learner, "sha": self.sha, "attempt": self.attempt}


class Chunk(
    NamedTuple(
        "_Chunk",
        [
            *((name, np.ndarray) for name in FIELDS),
            *((name, int) for name in ("seq", "policy", "step", "learner", "sha", "attempt")),
        ],
    )
):
    """Consecutive vector steps: the fields of :mod:`acpo_msgs_py.transition`, shapes
    ``(T, N, ...)``, then seq/step of the first one and the epoch attempt's identities."""

    __slots__ = ()

    def ids(self) -> dict[str, int]:
        return {"learner": self.learner, "sha": self.sha, "attempt": self.attempt}

    def fields(self) -> dict[str, np.ndarray]:
        """``{field: (T, N, ...)}`` in :data:`~acpo_msgs_py.transition.FIELDS` order."""
        return {name: getattr(self, name) for name in FIELDS}


class FinishedEpisode(NamedTuple):
    env: int
    policy: int
    ret: float
    length: int
    cost: tuple[float, ...]


class StepOutput(NamedTuple):
    """What one applied action produces: reward ``(N,)``, cost ``(N, K)``, the next
    observation (None when the epoch is complete), a full chunk (or None), finished episodes."""

    seq: int
    reward: np.ndarray
    cost: np.ndarray
    observation: Observation | None
    chunk: Chunk | None
    episodes: list[FinishedEpisode]


class LockstepSim:
    def __init__(self, config: SimConfig, render_size: tuple[int, int] | None = None) -> None:
        """``render_size``: ``(width, height)`` of env 0's frames (``env.render_first()``),
        None for a sim that does not render."""
        self.config = config
        # Sim j of several (equal num_envs) seeds its envs as indices j*N .. j*N+N-1.
        self.env = VectorEnv(
            config.task,
            config.num_envs,
            seed=config.seed,
            clip_actions=config.clip_actions,
            index_offset=config.sim_id * config.num_envs,
            render_size=render_size,
        )
        self.node = new_incarnation()
        self.follower = PolicyFollower(lambda metadata: sim_mismatches(config, metadata))
        self.steps_per_version = config.steps_per_epoch // config.num_envs  # 0: unlimited
        self.version: int | None = None
        self.learner = self.sha = self.attempt = 0
        self.seq = -1  # seq of the last observation issued
        self.step_index = 0
        self.awaiting = False  # an observation is out and waits for its action
        self.obs = np.zeros((config.num_envs, self.env.obs_dim), np.float32)
        self.obs_crc = 0
        self._chunk: list[tuple] = []
        self._chunk_start = (0, 0)
        self._episodes = RunningEpisodes(config.num_envs, self.env.num_costs)
        self.counters = {
            "actions_applied": 0,
            "actions_stale": 0,
            "actions_wrong_epoch": 0,
            "actions_wrong_obs": 0,
            "actions_wrong_sim": 0,
            "actions_unexpected": 0,
            "epochs_started": 0,
            "epochs_restarted": 0,
            "epochs_abandoned": 0,
            "resyncs_ignored": 0,
        }

    @property
    def epoch_complete(self) -> bool:
        return bool(self.steps_per_version) and self.step_index >= self.steps_per_version

    def offer_policy(
        self, a: Announcement, sole_publisher: bool = True
    ) -> tuple[Decision, Observation | None]:
        """A verified policy arrived: (re)start its epoch if :class:`PolicyFollower` says so."""
        decision = self.follower.offer(a, self.epoch_complete, sole_publisher)
        return decision, (self.start_epoch(a) if decision.kind == "start" else None)

    def retry_policy(
        self, sole_publisher: bool
    ) -> tuple[Decision, Announcement, Observation | None] | None:
        """Offer the deferred announcement again (the node's timer)."""
        got = self.follower.retry(self.epoch_complete, sole_publisher)
        if got is None:
            return None
        decision, a = got
        return decision, a, (self.start_epoch(a) if decision.kind == "start" else None)

    def start_epoch(self, a: Announcement) -> Observation:
        """Start ``a``'s epoch from its boundary (a fresh attempt) and issue its first obs."""
        if self.version is not None and self.step_index and not self.epoch_complete:
            self.counters["epochs_abandoned"] += 1
        same = (a.version, a.sha) == (self.version, self.sha)
        self.counters["epochs_restarted" if same else "epochs_started"] += 1
        self.version, self.learner, self.sha = a.version, a.learner, a.sha
        return self._restart()

    def _restart(self) -> Observation:
        self.attempt = new_incarnation()
        self.obs = self.env.reset_epoch(self.version)
        self._episodes.reset()
        self.step_index = 0
        self._chunk = []
        return self._issue()

    def _issue(self) -> Observation:
        self.seq += 1
        self.awaiting = True
        self.obs_crc = data_crc(self.obs)
        return self.current_observation()

    def current_observation(self) -> Observation | None:
        """The observation waiting for its action (to re-send it), if any."""
        if not self.awaiting:
            return None
        v = int(self.version)
        return Observation(
            self.obs.copy(), self.seq, v, self.step_index, self.learner, self.sha, self.attempt
        )

    def check(self, h: Any) -> str | None:
        """Why an action with header ``h`` (seq, policy, sim, learner, sha, attempt, crc) must
        be refused (the counter's name), or None."""
        if h.sim != self.config.sim_id:
            return "actions_wrong_sim"
        if not self.awaiting:
            return "actions_unexpected"
        if h.seq != self.seq:
            return "actions_stale"
        if (h.policy, h.learner, h.sha, h.attempt) != (
            self.version,
            self.learner,
            self.sha,
            self.attempt,
        ):
            return "actions_wrong_epoch"
        if h.crc != self.obs_crc:
            return "actions_wrong_obs"
        return None

    def resync(self, h: Any) -> Observation | None:
        """The executor cannot continue this attempt (it restarted): restart the epoch from its
        boundary, if ``h`` names the waiting observation; else count and ignore it."""
        if not (
            self.awaiting
            and h.sim == self.config.sim_id
            and (h.seq, h.attempt) == (self.seq, self.attempt)
        ):
            self.counters["resyncs_ignored"] += 1
            return None
        self.counters["epochs_restarted"] += 1
        return self._restart()

    def apply(self, action: np.ndarray, logp: np.ndarray) -> StepOutput:
        """Step every env with ``action (N, act_dim)`` (validated by the caller via check())."""
        out = self.env.step(action)
        self.awaiting = False
        self.counters["actions_applied"] += 1
        if not self._chunk:
            self._chunk_start = (self.seq, self.step_index)
        self._chunk.append(  # in acpo_msgs_py.transition.FIELDS order (a test checks Chunk's)
            (
                self.obs,
                out.next_obs,
                np.asarray(action, np.float32),
                np.asarray(logp, np.float32),
                out.reward,
                out.cost,
                out.terminated,
                out.truncated,
            )
        )
        version = int(self.version)
        episodes = [
            FinishedEpisode(e.env, version, e.ret, e.length, e.cost)
            for e in self._episodes.step(out.reward, out.cost, out.terminated | out.truncated)
        ]
        seq = self.seq
        self.step_index += 1
        self.obs = out.obs
        chunk = None
        if len(self._chunk) >= self.config.chunk_steps or self.epoch_complete:
            chunk = self._flush()
        observation = None if self.epoch_complete else self._issue()
        return StepOutput(seq, out.reward, out.cost, observation, chunk, episodes)

    def _flush(self) -> Chunk:
        columns = [np.stack(c) for c in zip(*self._chunk, strict=True)]
        self._chunk = []
        seq, step = self._chunk_start
        v = int(self.version)
        return Chunk(*columns, seq, v, step, self.learner, self.sha, self.attempt)

    def close(self) -> None:
        self.env.close()


# ------------------------------------------------------------------ the executor
@dataclass
class HeldPolicy:
    """A verified policy the executor can act with: ``policy`` has ``act(obs, deterministic)``,
    ``obs_dim`` and ``reseed(seed)``; ``envs`` the envs per sim and ``steps`` the vector steps
    per epoch of one sim that the learner announced."""

    learner: int
    version: int
    sha: int
    policy: Any
    seed: int
    envs: int
    steps: int


class Answer(NamedTuple):
    """What the executor does with an observation: ``act`` (draw an action with ``held``),
    ``resend`` (the cached answer ``reply``), ``resync`` (ask the sim to restart the epoch),
    ``wait`` (its policy is not here yet; kept as pending) or ``drop`` (``reason``: counted)."""

    kind: str
    held: HeldPolicy | None = None
    reply: Any = None
    reason: str = ""


@dataclass
class _Stream:
    attempt: int
    held: HeldPolicy
    next_step: int = 0
    last_seq: int = -1
    last_crc: int = -1
    last_reply: Any = None


class ExecutorCore:
    """Which observations the executor answers, with which policy and sampling stream.

    It keeps the last few verified policies, keyed by (learner, version, sha): an observation
    names the one to act with, so the executor never guesses which policy is in force. An epoch
    attempt's sampling stream starts at its step 0 (``reseed(stream_seed(seed, version))``,
    as the offline runner does); each observation is answered once, and a re-sent one gets the
    same answer again (no new draw). An observation of an attempt this executor did not start
    (it restarted, or missed step 0), or a second one under an answered ``seq`` with other data,
    gets a ``resync``: the sim restarts the epoch from its boundary.
    """

    def __init__(
        self,
        stream_seed: Callable[[int, int], int],
        deterministic: bool = False,
        keep: int = 4,
    ) -> None:
        self.stream_seed = stream_seed
        self.deterministic = deterministic
        self.keep = keep
        self.policies: OrderedDict[tuple[int, int, int], HeldPolicy] = OrderedDict()
        self.stream: _Stream | None = None
        self.newest: HeldPolicy | None = None

    def hold(self, held: HeldPolicy) -> bool:
        """Keep a verified policy (False: already held). The one in use is never evicted."""
        key = (held.learner, held.version, held.sha)
        if key in self.policies:
            return False
        self.policies[key] = held
        self.newest = held
        in_use = self.stream.held if self.stream is not None else None
        while len(self.policies) > self.keep:
            oldest = next(k for k, v in self.policies.items() if v is not in_use)
            del self.policies[oldest]
        return True

    def answer(self, h: Any, obs: np.ndarray) -> Answer:
        """Decide for observation header ``h`` and data ``obs (N, obs_dim)``."""
        held = self.policies.get((h.learner, h.policy, h.sha))
        if self.deterministic:  # deployment: the named policy, else the newest one
            held = held or self.newest
            if held is None:
                return Answer("wait")
            if obs.shape[1] != held.policy.obs_dim:
                return Answer("drop", reason="obs_malformed")
            return Answer("act", held)
        if held is None:
            return Answer("wait")
        if obs.shape != (held.envs, held.policy.obs_dim):
            return Answer("drop", reason="obs_malformed")
        s = self.stream
        if s is not None and s.attempt == h.attempt and s.held is held:
            if h.seq == s.last_seq:
                if h.crc != s.last_crc:  # two observations claim this seq: one is forged
                    return Answer("resync", held, reason="obs_conflict")
                return Answer("resend", held, s.last_reply)
            if h.step < s.next_step:
                return Answer("drop", reason="obs_stale")
            if h.step > s.next_step:
                return Answer("resync", held, reason="obs_gap")
        elif h.step == 0:
            held.policy.reseed(self.stream_seed(held.seed, held.version))
            self.stream = s = _Stream(h.attempt, held)
        else:
            return Answer("resync", held, reason="obs_unknown_attempt")
        if held.steps and h.step >= held.steps:
            return Answer("drop", reason="obs_over_budget")
        return Answer("act", held)

    def answered(self, h: Any, reply: Any) -> None:
        """Remember the action message sent for ``h`` (re-sent if the sim asks again)."""
        s = self.stream
        if s is not None and s.attempt == h.attempt:
            s.next_step, s.last_seq, s.last_crc, s.last_reply = h.step + 1, h.seq, h.crc, reply


# ------------------------------------------------------------------ the learner
class _SimPart(NamedTuple):
    attempt: int
    chunks: list
    steps: int


class EpochAssembly:
    """The learner's epoch in the making: per sim, the chunks of one attempt, in order.

    Chunks must carry this learner's incarnation, version and policy digest. A chunk at step 0
    of a new attempt restarts that sim's part (the old attempt's steps are discarded and
    counted); a chunk of an unknown attempt at a later step is from a dead attempt. Nothing is
    handed to the algorithm before every sim's part is complete, so a restart never leaves
    half an epoch in the rollout buffer.
    """

    def __init__(self, num_sims: int, steps_per_sim: int) -> None:
        self.num_sims, self.steps_per_sim = num_sims, steps_per_sim
        self.learner = self.version = self.sha = 0
        self.parts = [_SimPart(0, [], 0) for _ in range(num_sims)]
        self.discarded_steps = 0
        self.ready = False
        self.finished: tuple[int, list[int]] = (-1, [])  # the last epoch trained: its attempts

    def expect(self, learner: int, version: int, sha: int) -> None:
        """A new epoch (or the same one from its boundary): forget every part."""
        if self.ready:  # remember the finished epoch, to tell its re-sent chunks apart
            self.finished = (self.version, [p.attempt for p in self.parts])
            self.parts = [_SimPart(0, [], 0) for _ in range(self.num_sims)]
        self.learner, self.version, self.sha = learner, version, sha
        self.discard()
        self.ready = False

    def discard(self) -> int:
        lost = sum(p.steps for p in self.parts)
        self.discarded_steps += lost
        self.parts = [_SimPart(0, [], 0) for _ in range(self.num_sims)]
        return lost

    @property
    def steps(self) -> list[int]:
        return [p.steps for p in self.parts]

    def add(self, h: Any, chunk: Any, steps: int) -> tuple[str, int]:
        """File a decoded chunk (header ``h``, ``steps`` vector steps). Returns the counter it
        goes to and, for ``chunks_restarted``, the steps of the old attempt discarded. A chunk
        of an epoch already complete, re-sent by its sim, goes to ``chunks_repeated``."""
        if h.sim >= self.num_sims:
            return "chunks_wrong_sim", 0
        if self.ready:
            done, attempts = self.version, [p.attempt for p in self.parts]
        else:
            done, attempts = self.finished
        if h.policy == done and h.sim < len(attempts) and h.attempt == attempts[h.sim]:
            return "chunks_repeated", 0  # its sim re-sent a chunk of an epoch already complete
        if h.policy < self.version or (h.policy == self.version and self.ready):
            return "chunks_stale", 0
        if h.policy > self.version:
            return "chunks_future", 0
        if (h.learner, h.sha) != (self.learner, self.sha):
            return "chunks_foreign", 0
        part, lost, outcome = self.parts[h.sim], 0, "chunks_accepted"
        if h.attempt != part.attempt:
            if h.step != 0:
                return "chunks_wrong_attempt", 0
            lost = part.steps
            self.discarded_steps += lost
            if part.attempt:
                outcome = "chunks_restarted"
            part = _SimPart(h.attempt, [], 0)
        if h.step < part.steps:
            return "chunks_duplicate", 0
        if h.step > part.steps:
            return "chunks_out_of_order", 0
        if h.step + steps > self.steps_per_sim:
            return "chunks_overflow", 0
        part.chunks.append(chunk)
        self.parts[h.sim] = _SimPart(part.attempt, part.chunks, part.steps + steps)
        self.ready = all(p.steps == self.steps_per_sim for p in self.parts)
        return outcome, lost

    def epoch_block(self) -> dict[str, np.ndarray]:
        """The complete epoch as one block ``{field: (T, N, ...)}``, sims side by side (sim
        j's envs are columns j*N .. j*N+N-1), for the learner's buffer in one call."""
        block = {}
        for name in FIELDS:
            per_sim = [np.concatenate([getattr(c, name) for c in p.chunks]) for p in self.parts]
            block[name] = per_sim[0] if len(per_sim) == 1 else np.concatenate(per_sim, axis=1)
        return block


# ------------------------------------------------------------------ the watchdog
def peer_timeout_option(waiting_for: str = "a peer") -> Any:
    """The ``peer_timeout`` parameter of a node's options (every node has one)."""
    return option(
        10.0,
        f"report (log, /diagnostics WARN) after waiting this many seconds for {waiting_for} "
        "(0: never)",
        low=0.0,
    )


def status_period_option() -> Any:
    """The ``status_period`` parameter of a node's options (every node has one)."""
    return option(
        1.0, "publish this node's status on /diagnostics every this many seconds", low=0.1
    )


class Watchdog:
    """How long a node has waited for its peer, and when to say so (every ``timeout``)."""

    def __init__(self, timeout: float, now: float) -> None:
        self.timeout = timeout
        self.since = now
        self._reported = now

    def progress(self, now: float) -> None:
        self.since = self._reported = now

    def waited(self, now: float) -> float:
        return now - self.since

    def overdue(self, now: float) -> bool:
        """True once per ``timeout`` while the wait exceeds it (0: never)."""
        if not self.timeout or now - self.since < self.timeout:
            return False
        if now - self._reported < self.timeout:
            return False
        self._reported = now
        return True


def status_line(
    waiting: str, waited: float, peer_timeout: float, crowd: str, mismatch: str, watching: bool
) -> tuple[str, str]:
    """A node's ``/diagnostics`` level and message: OK with what it waits for, WARN once it has
    waited ``peer_timeout`` (0: never; only while ``watching``) or with a ``crowd`` report
    (second publishers, incompatible QoS), ERROR with a settings ``mismatch``."""
    level, message = "OK", f"waiting for {waiting}"
    if watching and peer_timeout and waited >= peer_timeout:
        level, message = "WARN", f"waited {waited:.1f} s for {waiting}"
    if crowd:
        level, message = "WARN", f"{message}; {crowd}"
    if mismatch:
        level, message = "ERROR", mismatch
    return level, message


def publisher_report(node: Any, subscription: Any, role: str) -> str:
    """'' if at most one node publishes on ``subscription``'s topic (the contract), else who
    does (``node``, ``subscription``: an rclpy node and one of its subscriptions)."""
    if subscription.get_publisher_count() <= 1:
        return ""
    infos = node.get_publishers_info_by_topic(subscription.topic_name)
    names = sorted(f"{i.node_namespace.rstrip('/')}/{i.node_name}" for i in infos)
    return (
        f"{len(names)} publishers on {subscription.topic_name} (only the {role} may publish):"
        f" {', '.join(names)}"
    )
