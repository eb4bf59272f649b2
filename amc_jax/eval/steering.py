"""Atomic steering protocol (paper Sec. "Atomic Steering", Table steering; SPEC section 5).

1. Standardize the 14-D arm-joint states (grippers excluded) of the source dataset and k-means them into K clusters
   (paper 250); pick S states per cluster (paper 4), seeded.
2. Source support: per (cluster, arm, mode) count the frames of the cluster whose FK label (the source annotations,
   never a steering outcome) is that mode: single [k, -1] or dual [k1, k2] (slot order canonical, ascending); keep
   the pairs seen >= min_support times (paper 5). A pair is reversal-supported when the exact reversed mode of the
   same cluster and arm is kept too.
3. Interventions: every kept pair x its cluster's S states. Per state, every prompt (each kept mode of the state's
   cluster, both arms, plus the Empty prompt "") is sampled with the SAME images, state, normalization, sampler and
   initial noise (drawn from (seed, frame) only): only the prompt changes.
4. Endpoint: FK of the horizon-50 predicted joints relative to the horizon-start TCP pose, as [dp, rotvec]
   (`amc_jax.eval.metrics`); metrics Absolute, Vs. Empty, Pair separation (reversal-supported subset).

5. Each intervention also scores the Empty endpoint against its requested atoms (the prompt-ignoring reference) and
   records its state's episode family, so the tables split atomic-episode from task-episode states.

The oracle (issue 16, item 5; `SteeringConfig.coordinate="oracle"`, `oracle_sampler`): the same interventions, but
the prompted arm's coordinate is the requested mode's code instead of the policy's z_M (everything else, the other
arm's coordinate included, is the policy's under that prompt). It separates grounding from execution: a policy that
steers with the oracle but not without it names the wrong code; one that does not steer with it cannot execute a code.

Outputs (`write_outputs`): records.jsonl.gz (one record per intervention; `amc_jax.eval.records`), steering.md and
steering.json rebuilt from the records alone (`amc_jax.eval.steering_table`: slices, Wilson intervals, pairs counted
once), steering_paths.png (TCP paths and rotation trajectories per prompt from a common start).

Axis legend: N source frames, K clusters, P prompts of one state, H horizon, arm axis 2 = [right, left].
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Callable
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from amc_jax.atoms import ARMS
from amc_jax.atoms import ATOM_NAMES
from amc_jax.atoms import HOLD
from amc_jax.atoms import atom_prompt
from amc_jax.conventions import LabelKind
from amc_jax.conventions import StateLayout
from amc_jax.eval import metrics as M
from amc_jax.eval import records as rec_lib
from amc_jax.eval import steering_table as ST
from amc_jax.kinematics import Robot
from amc_jax.labels.sidecar import load_sidecar
from amc_jax.lerobot import LeRobotDataset
from amc_jax.lerobot import episode_family
from amc_jax.lerobot import select_episodes

__all__ = [
    "Intervention",
    "SteeringConfig",
    "build_interventions",
    "cluster_states",
    "endpoint_displacements",
    "mode_prompt",
    "NothingMeasuredError",
    "run_quick",
    "run_steering",
    "select_states",
    "standardize_joints",
    "summarize",
    "supported_modes",
    "write_outputs",
]

LAYOUT = StateLayout.builtin()


class NothingMeasuredError(ValueError):
    """The protocol found nothing to measure (no supported mode, no intervention): a CLI exits 1 saying what is
    missing instead of writing a table of zeros with p = 1."""


def _label_census(kind: np.ndarray, atoms: np.ndarray) -> str:
    n_single, n_dual = (int((np.asarray(kind) == k).sum()) for k in (LabelKind.SINGLE, LabelKind.DUAL))
    return f"{len(kind)} source frames, arm labels: {n_single} single, {n_dual} dual"


def check_measurable(kind: np.ndarray, atoms: np.ndarray, counts: dict, cfg: SteeringConfig) -> None:
    """Raise `NothingMeasuredError` when the run made no intervention, naming what the data lacks."""
    if counts["interventions"] > 0:
        return
    census = _label_census(kind, atoms)
    if counts["pairs"] == 0:
        raise NothingMeasuredError(
            f"steering measured nothing: 0 interventions, since no (cluster, arm, mode) has min_support="
            f"{cfg.min_support} single or dual FK labels ({census}, {cfg.num_clusters} clusters). The protocol "
            "steers the atomic motions the labels find in the data: record atomic motion (see the counts "
            "`python -m amc_jax.labels` prints), or lower --set steering.min_support / steering.num_clusters"
        )
    raise NothingMeasuredError(
        f"steering measured nothing: 0 interventions ({counts['pairs']} supported modes but no selected state in "
        f"their clusters; {census}): raise --set steering.states_per_cluster or steering.max_states"
    )


JOINT_DIMS = LAYOUT.arm_joint_dims  # [q_L, q_R] of the state (grippers excluded)


@dataclasses.dataclass(frozen=True)
class SteeringConfig:
    num_clusters: int = 250
    states_per_cluster: int = 4
    min_support: int = 5
    seed: int = 0
    trans_threshold: float = M.TRANS_THRESHOLD_M
    rot_threshold: float = M.ROT_THRESHOLD_RAD
    max_states: int | None = None  # cap on the number of evaluated states (quick runs); None: all
    figure_examples: int = 3
    coordinate: str = "policy"  # "policy": the policy's z_M; "oracle": the requested mode's code (oracle_sampler)

    def __post_init__(self):
        if self.coordinate not in COORDINATES:
            raise ValueError(f"steering.coordinate must be one of {COORDINATES}, got {self.coordinate!r}")


COORDINATES = ("policy", "oracle")


@dataclasses.dataclass(frozen=True)
class Intervention:
    frame: int  # source frame of the state
    cluster: int
    arm: int  # 0 right, 1 left
    atoms: tuple[int, int]  # canonical mode, -1 pads a single
    support: int
    reversal_supported: bool

    @property
    def dual(self) -> bool:
        return self.atoms[1] >= 0


# ------------------------------------------------------------------------------------------- selection
def standardize_joints(states: np.ndarray, layout: StateLayout = LAYOUT) -> np.ndarray:
    """z-score of the arm joints (grippers excluded; the built-in robot's 14) over the given states (N, >= S) ->
    (N, J); constant dims stay 0. `layout`: the robot's state layout (default the built-in robot's)."""
    s = np.asarray(states, np.float64)
    if s.ndim != 2 or s.shape[1] < layout.state_dim:
        raise ValueError(f"states must be (N, >= {layout.state_dim}) in the robot's state layout, got {s.shape}")
    q = s[:, layout.arm_joint_dims]
    std = q.std(axis=0)
    return (q - q.mean(axis=0)) / np.where(std > 0, std, 1.0)


def cluster_states(states: np.ndarray, num_clusters: int, seed: int = 0, layout: StateLayout = LAYOUT) -> np.ndarray:
    """k-means cluster index per state (N,) over the standardized arm joints (sklearn, seeded)."""
    from sklearn.cluster import KMeans

    x = standardize_joints(states, layout)
    if not 1 <= num_clusters <= len(x):
        raise ValueError(f"num_clusters must be in [1, {len(x)}] (number of states), got {num_clusters}")
    km = KMeans(n_clusters=num_clusters, n_init=4, random_state=seed).fit(x)
    return km.labels_.astype(np.int32)


def canonical_mode(kind: int, atoms: Sequence[int] | np.ndarray) -> tuple[int, int] | None:
    """Mode of one arm's label: single (k, -1), dual (min, max); None for none / drop / hold."""
    if kind == LabelKind.SINGLE and 0 <= atoms[0] < HOLD:
        return (int(atoms[0]), -1)
    if kind == LabelKind.DUAL and min(atoms) >= 0:
        a, b = sorted(int(x) for x in atoms)
        return (a, b)
    return None


def supported_modes(
    clusters: np.ndarray, label_kind: np.ndarray, label_atoms: np.ndarray, min_support: int = 5
) -> dict[tuple[int, int, tuple[int, int]], int]:
    """{(cluster, arm, mode): count} of the modes seen >= min_support times in the cluster's source labels."""
    clusters, kind, atoms = np.asarray(clusters), np.asarray(label_kind), np.asarray(label_atoms)
    n = len(clusters)
    if kind.shape != (n, 2) or atoms.shape != (n, 2, 2):
        raise ValueError(f"labels must be kind (N, 2) and atoms (N, 2, 2) for N={n}, got {kind.shape} {atoms.shape}")
    counts: dict[tuple[int, int, tuple[int, int]], int] = {}
    for i in range(n):
        for arm in range(2):
            m = canonical_mode(int(kind[i, arm]), atoms[i, arm])
            if m is not None:
                key = (int(clusters[i]), arm, m)
                counts[key] = counts.get(key, 0) + 1
    return {k: c for k, c in sorted(counts.items()) if c >= min_support}


def select_states(clusters: np.ndarray, per_cluster: int, seed: int = 0) -> dict[int, np.ndarray]:
    """S source frames per cluster (all of them when the cluster is smaller), seeded, sorted."""
    rng = np.random.default_rng(seed)
    out = {}
    for c in np.unique(clusters):
        idx = np.flatnonzero(clusters == c)
        take = idx if len(idx) <= per_cluster else rng.choice(idx, per_cluster, replace=False)
        out[int(c)] = np.sort(take)
    return out


def build_interventions(
    supported: dict[tuple[int, int, tuple[int, int]], int], states: dict[int, np.ndarray]
) -> list[Intervention]:
    """Every supported (cluster, arm, mode) x the cluster's selected states, with the reversal-support flag."""
    out = []
    for (c, arm, mode), count in supported.items():
        has_rev = (c, arm, _reverse(mode)) in supported
        for f in states.get(c, ()):
            out.append(Intervention(int(f), c, arm, mode, count, has_rev))
    return out


def mode_prompt(arm: int, atoms: Sequence[int]) -> str:
    """The templated prompt of one arm's mode, in the simulation's wording (amc_jax.atoms)."""
    return " and ".join(atom_prompt({ARMS[arm]: int(k)}) for k in atoms if k >= 0)


def _reverse(atoms: tuple[int, int]) -> tuple[int, int]:
    r = [int(x) for x in M.reversed_mode(np.array(atoms)) if x >= 0]
    return (r[0], -1) if len(r) == 1 else tuple(sorted(r))


# ------------------------------------------------------------------------------------------- endpoints
def endpoint_displacements(robot, start_state: np.ndarray, chunks16: np.ndarray, *, path: bool = False) -> np.ndarray:
    """[dp, rotvec] per prompt and arm of the horizon endpoint (P, 2, 6) (path=True: every step, (P, H, 2, 6)).

    FK (MuJoCo C, float64) of the predicted absolute joints relative to the FK of the horizon-start state. The
    rotation is the spatial (base-frame) rotation vector accumulated along the chunk, sum_h log(R_h R_{h-1}^T)
    with R_0 the start: it equals log(R_H R_0^T) whenever the chunk turns about a fixed axis by less than pi, and
    stays signed beyond pi, where the endpoint log wraps to the opposite sign (a 190 deg turn about +z would read
    as 170 deg about -z and fail a +rz prompt it obeyed). Per-step increments are far below pi at 30 Hz.
    """
    from scipy.spatial.transform import Rotation

    chunks16 = np.asarray(chunks16, np.float64)
    s = robot.spec.state_dim
    if chunks16.ndim != 3 or chunks16.shape[-1] != s:
        raise ValueError(f"chunks must be (P, H, {s}) absolute joint targets, got {chunks16.shape}")
    n_p, h = chunks16.shape[:2]
    q0 = np.asarray(robot.qpos_from_state(np.asarray(start_state, np.float64)[:s]))
    qs = np.asarray(robot.qpos_from_state(chunks16.reshape(-1, s)))
    p0, r0 = _arm_slots(robot, *robot.fk_numpy(q0))
    p, r = _arm_slots(robot, *robot.fk_numpy(qs))  # (P*H, 2, 3), (P*H, 2, 3, 3)
    p, r = p.reshape(n_p, h, 2, 3), r.reshape(n_p, h, 2, 3, 3)
    prev = np.concatenate([np.broadcast_to(r0, (n_p, 1, 2, 3, 3)), r[:, :-1]], axis=1)
    step = np.einsum("phaij,phakj->phaik", r, prev)  # R_h R_{h-1}^T
    rv = np.cumsum(Rotation.from_matrix(step.reshape(-1, 3, 3)).as_rotvec().reshape(n_p, h, 2, 3), axis=1)
    out = np.concatenate([p - p0[None, None], rv], axis=-1)
    return out if path else out[:, -1]


def _arm_slots(robot, pos: np.ndarray, rot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """FK outputs (..., A, ...) of the robot's arms -> the [right, left] slots (..., 2, ...); an absent arm stays at
    the origin with the identity rotation (it never moves, and no intervention asks it to)."""
    names = tuple(robot.arm_names)
    if names == ARMS:
        return pos, rot
    p = np.zeros(pos.shape[:-2] + (2, 3))
    r = np.broadcast_to(np.eye(3), rot.shape[:-3] + (2, 3, 3)).copy()
    for k, name in enumerate(names):
        p[..., ARMS.index(name), :], r[..., ARMS.index(name), :, :] = pos[..., k, :], rot[..., k, :, :]
    return p, r


# ------------------------------------------------------------------------------------------- running
Sampler = Callable[[dict, list[str], np.ndarray], np.ndarray]  # (obs, prompts, noise (H, A)) -> (P, H, 16)


def prompt_bucket(n: int, minimum: int = 4) -> int:
    """Batch size for n prompts: the next power of two >= n (>= minimum), so that states with different numbers of
    supported modes share a few compiled shapes instead of compiling once per count."""
    b = max(int(minimum), 1)
    while b < n:
        b *= 2
    return b


def policy_sampler(policy, *, bucket_minimum: int = 4) -> Sampler:
    """The matched sampler of an InferencePolicy: one batch of prompts, one shared noise, zero force history.

    The batch is padded to `prompt_bucket(P)` rows with copies of the Empty prompt; rows are independent (no
    attention across the batch), so the padding never changes the real rows and is sliced off.
    """

    def sample(obs: dict, prompts: list[str], noise: np.ndarray) -> np.ndarray:
        n = len(prompts)
        padded = list(prompts) + [""] * (prompt_bucket(n, bucket_minimum) - n)
        return policy.infer_batch([obs] * len(padded), padded, noise=noise)[:n]

    return sample


def mode_code(codebook: np.ndarray, arm: int, atoms: Sequence[int]) -> np.ndarray:
    """The unit code of one arm's mode from a (2, M, Z) codebook: a single atom's code, a dual mode's two codes'
    normalized sum (the spherical midpoint, the Top-2 mixture at equal weights)."""
    cb = np.asarray(codebook, np.float64)[arm]
    cb = cb / np.linalg.norm(cb, axis=-1, keepdims=True)
    v = sum(cb[int(k)] for k in atoms if k >= 0)
    return v / np.linalg.norm(v)


def prompt_modes() -> dict[str, tuple[int, tuple[int, int]]]:
    """Every one-arm mode prompt of `mode_prompt` -> (arm, canonical atoms): singles and ascending duals."""
    out = {}
    for arm in range(len(ARMS)):
        for a in range(HOLD):
            out[mode_prompt(arm, (a, -1))] = (arm, (a, -1))
            for b in range(a + 1, HOLD):
                out[mode_prompt(arm, (a, b))] = (arm, (a, b))
    return out


def oracle_sampler(policy, codebook: np.ndarray, *, bucket_minimum: int = 4) -> Sampler:
    """`policy_sampler` with the prompted arm's coordinate replaced by the requested mode's code (`mode_code`);
    the Empty row, the other arm's coordinate, the prefix and the noise stay the policy's. Needs an AMC policy."""
    modes = prompt_modes()
    codes = {v: mode_code(codebook, *v).astype(np.float32) for v in modes.values()}

    def sample(obs: dict, prompts: list[str], noise: np.ndarray) -> np.ndarray:
        n = len(prompts)
        padded = list(prompts) + [""] * (prompt_bucket(n, bucket_minimum) - n)
        obs_b = [obs] * len(padded)
        _, z_m, _ = policy.encode(obs_b, padded)
        if z_m is None:
            raise ValueError("the oracle coordinate needs a policy with the AMC route (it has no z_M)")
        z = np.array(z_m, np.float32)
        for i, p in enumerate(prompts):
            if p:
                if p not in modes:
                    raise ValueError(f"oracle steering: {p!r} is not a one-arm mode prompt of mode_prompt()")
                arm, atoms = modes[p]
                z[i, arm] = codes[(arm, atoms)]
        return policy.infer_batch(obs_b, padded, noise=noise, z_override=z)[:n]

    return sample


def state_noise(seed: int, frame: int, shape: tuple[int, int]) -> np.ndarray:
    """The initial flow noise of one state: from (seed, frame) only, so every prompt and policy shares it."""
    import jax

    return np.asarray(jax.random.normal(jax.random.fold_in(jax.random.key(seed), frame), shape))


def run_steering(
    sampler: Sampler,
    get_obs: Callable[[int], dict],
    states: np.ndarray,
    label_kind: np.ndarray,
    label_atoms: np.ndarray,
    robot,
    cfg: SteeringConfig = SteeringConfig(),
    *,
    noise_shape: tuple[int, int] = (50, 32),
    frame_meta: Sequence[dict] | None = None,
) -> dict:
    """The whole protocol on source arrays; returns {"table", "slices", "counts", "records", "paths"}.

    frame_meta: per source index {"dataset_frame", "episode", "family"}, copied into each record; the record's slice
    is "atomic" for atomic-episode states and "task" otherwise (None: every state in slice "task", family unknown).
    """
    states = np.asarray(states, np.float32)
    if frame_meta is not None and len(frame_meta) != len(states):
        raise ValueError(f"frame_meta has {len(frame_meta)} entries for {len(states)} states")
    layout = getattr(robot, "layout", LAYOUT)  # the robot spec's state layout (the built-in robot's by default)
    clusters = cluster_states(states, cfg.num_clusters, cfg.seed, layout)
    supported = supported_modes(clusters, label_kind, label_atoms, cfg.min_support)
    chosen = select_states(clusters, cfg.states_per_cluster, cfg.seed)
    items = build_interventions(supported, chosen)
    frames = sorted({it.frame for it in items})
    if cfg.max_states is not None:
        frames = frames[: cfg.max_states]
        items = [it for it in items if it.frame in set(frames)]
    by_frame: dict[int, list[Intervention]] = {f: [] for f in frames}
    for it in items:
        by_frame[it.frame].append(it)
    thr = {"trans_threshold": cfg.trans_threshold, "rot_threshold": cfg.rot_threshold}
    records, paths = [], []
    for f in frames:
        # the prompts of one state: Empty, then every supported mode of its cluster (reversals are among them: a
        # reversal is supported exactly when the reversed mode is a supported pair of the same cluster and arm)
        keys = [None] + sorted({(it.arm, it.atoms) for it in by_frame[f]})
        prompts = [""] + [mode_prompt(arm, a) for arm, a in keys[1:]]
        noise = state_noise(cfg.seed, f, noise_shape)
        obs = get_obs(f)
        chunks16 = np.asarray(sampler(obs, prompts, noise))
        path_all = endpoint_displacements(robot, states[f], chunks16, path=True)  # (P, H, 2, 6)
        disp = path_all[:, -1]  # (P, 2, 6)
        at = {k: i for i, k in enumerate(keys)}
        meta = dict(frame_meta[f]) if frame_meta is not None else {"family": None}
        for it in by_frame[f]:
            i = at[(it.arm, it.atoms)]
            rec = {"frame": f, **meta, "slice": "atomic" if meta.get("family") == "atomic" else "task",
                   "cluster": it.cluster, "arm": ARMS[it.arm], "atoms": list(it.atoms),
                   "mode": "+".join(ATOM_NAMES[k] for k in it.atoms if k >= 0), "dual": it.dual,
                   "support": it.support, "reversal_supported": it.reversal_supported,
                   "prompt": prompts[i], "disp": disp[i, it.arm].tolist(),
                   "disp_empty": disp[0, it.arm].tolist()}  # fmt: skip
            a = np.array(it.atoms)
            rec["absolute"] = bool(M.absolute_success(disp[i, it.arm], a, **thr))
            rec["vs_empty"] = bool(M.vs_empty_success(disp[i, it.arm], disp[0, it.arm], a, **thr))
            # the prompt-ignoring reference: the Empty endpoint scored against the requested atoms
            rec["absolute_empty"] = bool(M.absolute_success(disp[0, it.arm], a, **thr))
            if it.reversal_supported:
                j = at[(it.arm, _reverse(it.atoms))]
                rec["disp_reversed"] = disp[j, it.arm].tolist()
                rec["pair_separation"] = bool(M.pair_separation(disp[i, it.arm], disp[j, it.arm], a,
                                                                np.array(_reverse(it.atoms)), **thr))  # fmt: skip
            records.append(rec)
            plotted = {(e["frame"], e["arm"], frozenset(e["modes"])) for e in paths}
            pair = (f, it.arm, frozenset((it.atoms, _reverse(it.atoms))))
            if it.reversal_supported and len(paths) < cfg.figure_examples and pair not in plotted:
                j = at[(it.arm, _reverse(it.atoms))]
                path = path_all[[i, 0, j], :, it.arm]
                paths.append({"frame": f, "arm": it.arm, "labels": [prompts[i], "Empty", prompts[j]], "path": path,
                              "modes": (it.atoms, _reverse(it.atoms))})  # fmt: skip
    counts = {"clusters": int(cfg.num_clusters), "pairs": len(supported),
              "pairs_single": sum(1 for k in supported if k[2][1] < 0),
              "pairs_dual": sum(1 for k in supported if k[2][1] >= 0), "states": len(frames),
              "states_right": len({r["frame"] for r in records if r["arm"] == "right"}),
              "states_left": len({r["frame"] for r in records if r["arm"] == "left"}),
              "states_atomic": len({r["frame"] for r in records if r["slice"] == "atomic"}),
              "states_task": len({r["frame"] for r in records if r["slice"] == "task"}),
              "interventions": len(records)}  # fmt: skip
    return {"table": summarize(records), "slices": ST.slice_rows(records), "counts": counts, "records": records,
            "paths": paths}  # fmt: skip


def summarize(records: Sequence[dict]) -> list[dict]:
    """Per atom type over all states: n interventions, Absolute / Vs. Empty / Empty-endpoint Absolute (%, with 95%
    Wilson intervals), and Pair sep. (%) over the independent reversal pairs (n_pair; n_pair_ends counts both ends).

    A percentage over an empty subset is None (printed "-"); see `amc_jax.eval.steering_table`."""
    return ST.type_rows(records)


def plot_paths(paths: Sequence[dict], out_png: str | os.PathLike) -> None:
    """Per example: translation paths in two projections (x-y, x-z, mm) and the signed rotation trajectories (deg)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = max(1, len(paths))
    fig, axes = plt.subplots(n, 3, figsize=(12, 3.6 * n), squeeze=False)
    colors = ("tab:blue", "tab:gray", "tab:red")
    for row, ex in zip(axes, paths):
        p = np.asarray(ex["path"])  # (3 prompts, H, 6)
        for k, (lab, col) in enumerate(zip(ex["labels"], colors)):
            t = 1000.0 * p[k, :, :3]
            for ax, (a, b) in zip(row[:2], ((0, 1), (0, 2))):
                ax.plot(t[:, a], t[:, b], color=col, label=lab)
                ax.annotate("", xy=(t[-1, a], t[-1, b]), xytext=(t[-2, a], t[-2, b]),
                            arrowprops={"arrowstyle": "->", "color": col})  # fmt: skip
            r = np.degrees(p[k, :, 3:])
            for c, ls in zip(range(3), ("-", "--", ":")):
                row[2].plot(r[:, c], color=col, ls=ls, label=f"{lab} r{'xyz'[c]}" if k == 0 else None)
        for ax, (a, b) in zip(row[:2], (("x", "y"), ("x", "z"))):
            ax.plot([0], [0], "ko")
            ax.set_xlabel(f"{a} (mm)")
            ax.set_ylabel(f"{b} (mm)")
            ax.set_aspect("equal", adjustable="datalim")
        row[0].set_title(f"frame {ex['frame']}, {ARMS[ex['arm']]} arm")
        row[0].legend(fontsize=7)
        row[2].set_xlabel("step")
        row[2].set_ylabel("rotation (deg)")
        row[2].legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(out_png, dpi=90)
    plt.close(fig)


def write_outputs(result: dict, out_dir: str | os.PathLike, cfg: SteeringConfig | None = None,
                  meta: dict | None = None) -> Path:  # fmt: skip
    """records.jsonl.gz (one record per intervention), then steering.md / steering.json rebuilt from the records
    alone, and steering_paths.png; returns the markdown path. meta: the policy (checkpoint, route, budget)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    header = {
        "config": dataclasses.asdict(cfg) if cfg else None,
        "counts": result["counts"],
        "policy": dict(meta or {}),
    }
    rec_lib.write_records(out, "steering", header, result["records"])
    header, records = rec_lib.read_records(out, "steering")
    (out / "steering.md").write_text(ST.markdown_run(header, records))
    payload = {"config": header["config"], "policy": header["policy"], "counts": header["counts"],
               "table": ST.type_rows(records), "slices": ST.slice_rows(records)}  # fmt: skip
    (out / "steering.json").write_text(json.dumps(payload, indent=1))
    plot_paths(result["paths"], out / "steering_paths.png")
    return out / "steering.md"


# ------------------------------------------------------------------------------------------- dataset entry points
def source_arrays(dataset, labels: dict | None = None, split: str | None = "train"):
    """(states (N, 16), label_kind (N, 2), label_atoms (N, 2, 2), frames (N,), dataset) of the split's frames.

    dataset: a LeRobot root (opened with `LeRobotDataset`) or an opened reader; labels: the sidecar arrays
    (default: read from `ROOT/amc_labels`).
    """
    ds = LeRobotDataset(dataset) if isinstance(dataset, (str, os.PathLike)) else dataset
    if labels is None:
        if not isinstance(dataset, (str, os.PathLike)):
            raise ValueError("source_arrays: pass the label sidecar arrays with an opened dataset")
        labels = load_sidecar(Path(dataset) / "amc_labels")
    states = np.asarray(ds.column("observation.state"), np.float32)
    kind, atoms = np.asarray(labels["label_kind"]), np.asarray(labels["label_atoms"])
    if len(kind) != len(states):
        raise ValueError(f"label sidecar has {len(kind)} frames, the dataset {len(states)}")
    frames = np.arange(len(states))
    if split is not None:
        eps = select_episodes(ds, splits=(split,))
        frames = np.concatenate([np.arange(*ds.episode_bounds(e)) for e in eps]) if eps else np.zeros(0, int)
    if not len(frames):
        raise ValueError(f"no frames in split {split!r}")
    return states[frames], kind[frames], atoms[frames], frames, ds


def dataset_obs(ds, frame: int | np.integer) -> dict:
    """The raw observation dict (state, images) of one dataset frame."""
    state = np.asarray(ds.column("observation.state")[int(frame)], np.float32)
    images = {k: np.asarray(ds.images(k, [int(frame)])[0]) for k in ds.image_keys}
    return {"state": state, "images": images}


def frame_meta(ds, frames: np.ndarray) -> list[dict]:
    """Per dataset frame: {"dataset_frame", "episode", "family"} (the episode's meta family: atomic or a task)."""
    bounds = np.array([ds.episode_bounds(e) for e in range(int(ds.num_episodes))], np.int64).reshape(-1, 2)
    eps = np.searchsorted(bounds[:, 1], np.asarray(frames, np.int64), side="right")
    fams = {int(e): _family(ds, int(e)) for e in np.unique(eps)}
    return [{"dataset_frame": int(f), "episode": int(e), "family": fams[int(e)]} for f, e in zip(frames, eps)]


def _family(ds, ep: int) -> str | None:
    """The episode's task family, or None for a dataset that records none (not written by amc_jax.sim)."""
    try:
        return episode_family(ds.episode_meta(ep), ep)
    except KeyError:
        return None


def run_on_dataset(policy, dataset, out_dir, cfg: SteeringConfig = SteeringConfig(), robot=None,
                   labels: dict | None = None, meta: dict | None = None) -> dict:  # fmt: skip
    """The protocol on a dataset (root or opened reader) with an InferencePolicy; writes the outputs (meta: the
    policy's description for the records header)."""

    robot = robot or Robot.builtin()
    states, kind, atoms, frames, ds = source_arrays(dataset, labels)
    if cfg.coordinate == "oracle":
        raw = np.asarray(policy.params["amc"]["codebook"])  # (2, M, Z); mode_code normalizes
        sampler = oracle_sampler(policy, raw)
    else:
        sampler = policy_sampler(policy)
    result = run_steering(
        sampler,
        lambda i: dataset_obs(ds, frames[i]),
        states,
        kind,
        atoms,
        robot,
        cfg,
        noise_shape=(policy.horizon, policy.action_dim),
        frame_meta=frame_meta(ds, frames),
    )
    check_measurable(kind, atoms, result["counts"], cfg)
    write_outputs(result, out_dir, cfg, meta)
    return result


def run_quick(policy, dataset_dir, out_dir, *, num_clusters: int = 8, states_per_cluster: int = 2,
              min_support: int = 5, max_states: int | None = 8, seed: int = 0,
              coordinate: str = "policy") -> str:  # fmt: skip
    """The quickstart: a small protocol (few clusters and states); prints and returns the markdown table."""
    cfg = SteeringConfig(num_clusters=num_clusters, states_per_cluster=states_per_cluster, min_support=min_support,
                         max_states=max_states, seed=seed, coordinate=coordinate)  # fmt: skip
    run_on_dataset(policy, dataset_dir, out_dir, cfg)
    md = (Path(out_dir) / "steering.md").read_text()
    print(md)
    return md
