"""
Benchmark presets: which variants (an RL Zoo ``--algo`` plus ``-params``) run on which environments, how long, how often
they are evaluated, with which seeds.

Every run goes through RL Zoo's training with the YAML of its algorithm (``hyperparams/<algo>.yml`` of sb3_t4; the
one-step ``sac``/``td3`` baselines take the same entry with the trace keys removed, see
:func:`sb3_t4.experiments.runner.baseline_config`), so that a preset only states its *budget* overrides.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Mapping, Sequence

from sb3_t4.operators import OPERATORS, operator_order
from sb3_t4.registry import RegistryView

__all__ = [
    "PRESETS",
    "EnvBudget",
    "Preset",
    "Variant",
    "cap_variants",
    "estimate_cost",
    "get_preset",
    "operator_kwargs_param",
]


@dataclasses.dataclass(frozen=True)
class Variant:
    """
    One configuration: an RL Zoo algorithm and its ``-params`` overrides.

    :param name: unique key (the run folder's name, the label in tables and plots)
    :param algo: RL Zoo ``--algo`` (``sac``, ``td3``, ``sac_t4``, ``sac_nstep``, ...)
    :param params: ``-params`` overrides, each value a Python expression as RL Zoo evaluates it
        (strings need inner quotes: ``{"operator_kwargs": "dict(disagreement='coupling')"}``)
    :param label: human-readable name for plots
    """

    name: str
    algo: str
    params: tuple[tuple[str, str], ...] = ()
    label: str = ""

    @property
    def backbone(self) -> str:
        return self.algo.split("_")[0]

    @property
    def display(self) -> str:
        return self.label or self.name


@dataclasses.dataclass(frozen=True)
class EnvBudget:
    """
    An environment with its budget in a preset.

    :param env: Gymnasium id
    :param steps: environment steps per run (RL Zoo ``-n``)
    :param eval_freq: evaluate every that many steps (RL Zoo ``--eval-freq``)
    :param eval_episodes: episodes per evaluation (RL Zoo ``--eval-episodes``)
    :param params: ``-params`` overrides applied to every variant on this env (before the variant's own)
    :param checkpoint_freq: save a checkpoint of a run (its model and replay buffer) every that many env steps, from
        which a stopped run goes on (:mod:`sb3_t4.experiments.checkpoints`); 0: none, a stopped run restarts from
        step 0. Not part of the run's spec: a run is the same run whether it was checkpointed or not
    """

    env: str
    steps: int
    eval_freq: int
    eval_episodes: int = 5
    params: tuple[tuple[str, str], ...] = ()
    checkpoint_freq: int = 0

    def __post_init__(self) -> None:
        if self.checkpoint_freq < 0:
            raise ValueError(f"checkpoint_freq must be >= 0, got {self.checkpoint_freq}")


@dataclasses.dataclass(frozen=True)
class Preset:
    """A named benchmark: variants x envs x seeds, with a description and (optionally) a cost estimate."""

    name: str
    description: str
    variants: tuple[Variant, ...]
    envs: tuple[EnvBudget, ...]
    seeds: tuple[int, ...]
    #: ``name -> variant names``: variants compared in the report with T4 (``t4`` is compared with each ``baselines``)
    t4: tuple[str, ...] = ()
    baselines: tuple[str, ...] = ()

    def variant(self, name: str) -> Variant:
        for variant in self.variants:
            if variant.name == name:
                return variant
        raise KeyError(f"Preset {self.name!r} has no variant {name!r}: {[v.name for v in self.variants]}")

    def select(
        self,
        variants: Iterable[str] | None = None,
        envs: Iterable[str] | None = None,
        seeds: Sequence[int] | None = None,
        steps: int | None = None,
        eval_freq: int | None = None,
        eval_episodes: int | None = None,
        params: Sequence[tuple[str, str]] = (),
        checkpoint_freq: int | None = None,
    ) -> Preset:
        """A copy restricted to some variants/envs, with other seeds, or with a budget, ``-params`` or checkpoint
        override."""
        chosen = self.variants if variants is None else tuple(self.variant(name) for name in variants)
        env_list = self.envs
        if envs is not None:
            wanted = list(envs)
            unknown = set(wanted) - {budget.env for budget in self.envs}
            if unknown:
                raise KeyError(f"Preset {self.name!r} has no env {sorted(unknown)}: {[b.env for b in self.envs]}")
            env_list = tuple(budget for budget in self.envs if budget.env in wanted)
        replaced = []
        for budget in env_list:
            changes: dict = {}
            if steps is not None:
                changes["steps"] = steps
            if eval_freq is not None:
                changes["eval_freq"] = eval_freq
            if eval_episodes is not None:
                changes["eval_episodes"] = eval_episodes
            if params:
                changes["params"] = tuple(budget.params) + tuple(params)
            if checkpoint_freq is not None:
                changes["checkpoint_freq"] = checkpoint_freq
            replaced.append(dataclasses.replace(budget, **changes))
        return dataclasses.replace(
            self,
            variants=chosen,
            envs=tuple(replaced),
            seeds=self.seeds if seeds is None else tuple(seeds),
            t4=tuple(name for name in self.t4 if name in {v.name for v in chosen}),
            baselines=tuple(name for name in self.baselines if name in {v.name for v in chosen}),
        )

    @property
    def n_runs(self) -> int:
        return len(self.variants) * len(self.envs) * len(self.seeds)

    @property
    def total_steps(self) -> int:
        return len(self.variants) * len(self.seeds) * sum(budget.steps for budget in self.envs)


def _params(**params: str) -> tuple[tuple[str, str], ...]:
    return tuple(params.items())


def operator_kwargs_param(**options: object) -> str:
    """The ``-params`` value of ``operator_kwargs`` (a Python expression, as RL Zoo evaluates it): ``dict(k='v')``."""
    return "dict(" + ",".join(f"{key}={value!r}" for key, value in options.items()) + ")"


def _operators(backbone: str) -> tuple[Variant, ...]:
    """
    One-step, SB3's own ``n_steps=5``, then every registered operator but one-step in report order (``order``), with
    one variant per value of the first option the operator declares choices for (``option_choices``; the first value
    keeps the plain name): for the built-in operators nstep, PQL, Retrace, T4 (paper proxy) and T4 (coupling proxy).
    """
    upper = backbone.upper()
    variants = [
        Variant(backbone, backbone, label=f"{upper} (one-step)"),
        Variant(f"{backbone}_n5", backbone, _params(n_steps="5"), label=f"{upper} SB3 n_steps=5"),
    ]
    for operator in operator_order():
        if operator == "one_step":
            continue
        label = f"{upper}-{OPERATORS[operator].label or operator}"
        algo = f"{backbone}_{operator}"
        choices = OPERATORS[operator].option_choices
        if not choices:
            variants.append(Variant(algo, algo, label=label))
            continue
        option, values = next(iter(choices.items()))
        suffix = " p" if option == "disagreement" else ""  # T4's proxies are labelled by the p they estimate
        for i, value in enumerate(values):
            params = _params(operator_kwargs=operator_kwargs_param(**{option: value}))
            variants.append(Variant(algo if i == 0 else f"{algo}_{value}", algo, params, f"{label} ({value}{suffix})"))
    return tuple(variants)


def _split(variants: Sequence[Variant]) -> dict[str, tuple[str, ...]]:
    """``t4`` (the T4 variants, compared in the report with each baseline) and ``baselines`` (every other variant)."""
    t4 = tuple(v.name for v in variants if v.algo.endswith("_t4"))
    return {"t4": t4, "baselines": tuple(v.name for v in variants if v.name not in t4)}


def cap_variants(backbone: str = "sac", caps: Sequence[int] = (3, 5, 10, 20)) -> tuple[Variant, ...]:
    """The cap-length ablation (the paper's Figure 1a): ``cap_length`` in ``caps`` for t4, pql and nstep."""
    upper = backbone.upper()
    variants = []
    for operator, label in (("t4", "T4"), ("pql", "PQL"), ("nstep", "nstep")):
        for cap in caps:
            variants.append(
                Variant(
                    f"{backbone}_{operator}_cap{cap}",
                    f"{backbone}_{operator}",
                    _params(cap_length=str(cap)),
                    label=f"{upper}-{label} K={cap}",
                )
            )
    return tuple(variants)


MUJOCO = ("Hopper-v5", "HalfCheetah-v5", "Walker2d-v5", "Ant-v5", "Humanoid-v5")

#: ``policy_kwargs`` of the Hopper presets: the packaged MuJoCo network with torch's fused Adam for every variant,
#: baselines included, so that wall-clock curves compare critic targets, not optimizer implementations (the update is
#: the same Adam; ``fused`` only changes how it is computed).
HOPPER_POLICY_KWARGS = "dict(net_arch=[256,256],optimizer_kwargs=dict(fused=True))"

#: The hopper preset's comparison (the paper's Figure 4 variants but the uncorrected nstep, which the paper omits there).
HOPPER_VARIANTS = ("sac", "sac_n5", "sac_pql", "sac_retrace", "sac_t4", "sac_t4_coupling")

HOPPER_BUDGET = EnvBudget(
    "Hopper-v5", steps=40_000, eval_freq=2_000, eval_episodes=5, params=_params(policy_kwargs=HOPPER_POLICY_KWARGS)
)


def _hopper_ablation(caps: Sequence[int] = (3, 10, 20)) -> tuple[Variant, ...]:
    """Figure 1a on Hopper: cap K for SAC-T4 (paper proxy), SAC-PQL and SB3's SAC ``n_steps=K``; K=5 is in ``hopper``."""
    variants = []
    for cap in caps:
        variants.append(
            Variant(
                f"sac_t4_cap{cap}",
                "sac_t4",
                _params(cap_length=str(cap), operator_kwargs=operator_kwargs_param(disagreement="paper")),
                label=f"SAC-T4 K={cap}",
            )
        )
        variants.append(Variant(f"sac_pql_cap{cap}", "sac_pql", _params(cap_length=str(cap)), label=f"SAC-PQL K={cap}"))
        variants.append(Variant(f"sac_n{cap}", "sac", _params(n_steps=str(cap)), label=f"SAC SB3 n_steps={cap}"))
    return tuple(variants)


#: The sparse preset's task: DeepMind Control's cartpole swing-up with a sparse reward (sb3_t4.envs; 1000-step episodes,
#: reward 1 only while the pole is upright and the cart centred, returns in [0, 1000]).
SPARSE_ENV = "dmc-cartpole-swingup_sparse-v0"

#: The paper's Figure 5 (top) comparison: T4 against Peng's Q(lambda) and n-step (SB3's own n_steps=5), plus one-step SAC.
SPARSE_VARIANTS = ("sac", "sac_n5", "sac_pql", "sac_t4", "sac_t4_coupling")

#: Figure 5 (top) sized for about an hour with 2 workers on a 2-core CPU (see its description).
SPARSE = Preset(
    name="sparse",
    description=(
        "The paper's Figure 5 (top), sparse-reward control: DeepMind Control's cartpole swingup_sparse "
        f"({SPARSE_ENV}, pip install 'sb3_t4[dmc]') with the packaged DMC hyperparameters (the MuJoCo Tables 2-3 "
        "settings, learning_starts 5000), 40k env steps (40 episodes), 3 seeds, evaluation every 2500 steps (5 "
        "episodes); one-step SAC, SB3's SAC n_steps=5, SAC-PQL, SAC-T4 with each proxy; every variant with torch's fused "
        "Adam. 15 runs, about an hour with 2 workers on an otherwise idle 2-core CPU (DMC steps cost as much as Hopper's)."
    ),
    variants=tuple(v for v in _operators("sac") if v.name in SPARSE_VARIANTS),
    envs=(
        EnvBudget(
            SPARSE_ENV, steps=40_000, eval_freq=2_500, eval_episodes=5, params=_params(policy_kwargs=HOPPER_POLICY_KWARGS)
        ),
    ),
    seeds=(0, 1, 2),
    t4=("sac_t4", "sac_t4_coupling"),
    baselines=("sac", "sac_n5", "sac_pql"),
)


#: The second sparse task: DeepMind Control's ball-in-cup catch (reward 1 only while the ball is in the cup). One-step
#: SAC first catches the ball after about 12k steps, so a short budget with frequent evaluations compares learning speed.
SPARSE_CATCH_ENV = "dmc-ball_in_cup-catch-v0"

#: Figure 5 (top) on a sparse task the baselines learn at this machine's budget: the sparse preset's variants, 20k steps,
#: 5 seeds, an evaluation every 1000 steps.
SPARSE_CATCH = Preset(
    name="sparse-catch",
    description=(
        "The paper's Figure 5 (top) on a sparse task that one-step SAC learns within the budget: DeepMind Control's "
        f"ball_in_cup catch ({SPARSE_CATCH_ENV}, pip install 'sb3_t4[dmc]'), the packaged DMC hyperparameters "
        "(learning_starts 5000), 20k env steps (20 episodes), 5 seeds, evaluation every 1000 steps (5 episodes); the "
        "sparse preset's variants, every one with torch's fused Adam. 25 runs, about an hour with 2 workers on an "
        "otherwise idle 2-core CPU."
    ),
    variants=SPARSE.variants,
    envs=(dataclasses.replace(SPARSE.envs[0], env=SPARSE_CATCH_ENV, steps=20_000, eval_freq=1_000),),
    seeds=(0, 1, 2, 3, 4),
    t4=SPARSE.t4,
    baselines=SPARSE.baselines,
)


#: The recommended chunk length of sequence sampling (benchmarks/speed.md, "Sequence sampling").
CHUNK_LENGTH = 8


def _chunk_variants(caps: Sequence[int] = (5, 20), chunk_length: int = CHUNK_LENGTH) -> tuple[Variant, ...]:
    """SAC-T4 (paper proxy) at each cap K, with independent segments (C = 1) and with chunks of ``chunk_length``."""
    variants = []
    for cap in caps:
        for chunk in (1, chunk_length):
            params = _params(cap_length=str(cap), chunk_length=str(chunk))
            variants.append(Variant(f"sac_t4_k{cap}_c{chunk}", "sac_t4", params, label=f"SAC-T4 K={cap} C={chunk}"))
    return tuple(variants)


#: Sequence sampling against independent segments, on the hopper preset's task and budget.
HOPPER_CHUNKS = Preset(
    name="hopper-chunks",
    description=(
        "Sequence sampling on Hopper-v5 (the hopper preset's hyperparameters and budget: 40k env steps, evaluation "
        f"every 2k steps, 5 episodes), 5 seeds: SAC-T4 (paper proxy) at K=5 and K=20, each with independent segments "
        f"(chunk_length 1) and with chunks of {CHUNK_LENGTH} consecutive starts; every variant with torch's fused Adam."
    ),
    variants=_chunk_variants(),
    envs=(HOPPER_BUDGET,),
    seeds=(0, 1, 2, 3, 4),
    t4=tuple(f"sac_t4_k{cap}_c{CHUNK_LENGTH}" for cap in (5, 20)),
    baselines=tuple(f"sac_t4_k{cap}_c1" for cap in (5, 20)),
)


#: The mission's own task, Walker2d-v5, at 100k steps (the budget at which the sample-efficiency literature reports):
#: the sparse preset's variants (the paper's Figure 4 comparison without Retrace, which Hopper already covers).
WALKER_VARIANTS = ("sac", "sac_n5", "sac_pql", "sac_t4", "sac_t4_coupling")

#: The walker variants that later features added (run by a commit that has them): SAC-T4 at K = 20 with sequence
#: sampling at the recommended chunk length, one-step TQC (sb3-contrib, the zoo's own) and TQC-T4.
WALKER_LATER = (
    Variant(
        f"sac_t4_k20_c{CHUNK_LENGTH}",
        "sac_t4",
        _params(cap_length="20", chunk_length=str(CHUNK_LENGTH)),
        label=f"SAC-T4 K=20 C={CHUNK_LENGTH}",
    ),
    Variant("tqc", "tqc", label="TQC"),
    Variant("tqc_t4", "tqc_t4", label="TQC-T4"),
)

WALKER = Preset(
    name="walker",
    description=(
        "The mission's task at the sample-efficiency budget: Walker2d-v5 with the packaged MuJoCo hyperparameters "
        "(Tables 2-3: batch 100, lr 1e-3, learning_starts 10000, K=5, lambda 0.7), 100k env steps, 5 seeds, evaluation "
        "every 5k steps (10 episodes); one-step SAC, SB3's SAC n_steps=5, SAC-PQL, SAC-T4 with each proxy, then "
        f"SAC-T4 at K=20 with chunks of {CHUNK_LENGTH}, one-step TQC and TQC-T4 (the zoo's TQC settings, tqc_t4.yml); "
        "every variant with torch's fused Adam."
    ),
    variants=(*(v for v in _operators("sac") if v.name in WALKER_VARIANTS), *WALKER_LATER),
    envs=(
        dataclasses.replace(
            HOPPER_BUDGET, env="Walker2d-v5", steps=100_000, eval_freq=5_000, eval_episodes=10, checkpoint_freq=10_000
        ),
    ),
    seeds=(0, 1, 2, 3, 4),
    t4=("sac_t4", "sac_t4_coupling", f"sac_t4_k20_c{CHUNK_LENGTH}", "tqc_t4"),
    baselines=("sac", "sac_n5", "sac_pql", "tqc"),
)


#: The paper's Figure 7 (TD3 variants on MuJoCo) on the mission's task, with the walker preset's budget and protocol.
WALKER_TD3_VARIANTS = ("td3", "td3_n5", "td3_pql", "td3_retrace", "td3_t4")

WALKER_TD3 = Preset(
    name="walker-td3",
    description=(
        "The paper's Figure 7 on the mission's task: Walker2d-v5 with the packaged TD3 MuJoCo hyperparameters "
        "(Tables 2-3: batch 100, lr 1e-3, learning_starts 10000, Gaussian exploration noise 0.1, target policy noise "
        "0.2 clipped at 0.5, policy delay 2, K=5, lambda 0.7), the walker preset's budget and protocol (100k env steps, "
        "5 seeds, evaluation every 5k steps over 10 episodes, checkpoints every 10k steps); one-step TD3, SB3's TD3 "
        "n_steps=5, TD3-PQL, TD3-Retrace and TD3-T4 (paper proxy); every variant with torch's fused Adam."
    ),
    variants=tuple(v for v in _operators("td3") if v.name in WALKER_TD3_VARIANTS),
    envs=WALKER.envs,
    seeds=WALKER.seeds,
    t4=("td3_t4",),
    baselines=("td3", "td3_n5", "td3_pql", "td3_retrace"),
)


#: The best configuration of each Walker2d-v5 trace-only Optuna study (benchmarks/walker-tuned/: 24 trials of 50k
#: steps each), run on seeds no trial used with the walker preset's budget and protocol. SAC-T4's best was its packaged
#: trial (K=5, lambda 0.7, paper proxy) at the study's chunk length; SB3 SAC's was n_steps=9; SAC-PQL's K=9, lambda 0.33.
WALKER_TUNED_VARIANTS = (
    Variant(
        "sac_t4_tuned",
        "sac_t4",
        _params(
            cap_length="5",
            lambda_="0.7",
            operator_kwargs=operator_kwargs_param(disagreement="paper"),
            chunk_length=str(CHUNK_LENGTH),
        ),
        label=f"SAC-T4 tuned (K=5, lambda 0.7, paper p, C={CHUNK_LENGTH})",
    ),
    Variant("sac_tuned", "sac", _params(n_steps="9"), label="SAC SB3 tuned (n_steps=9)"),
    Variant(
        "sac_pql_tuned",
        "sac_pql",
        _params(cap_length="9", lambda_="0.3303348210038741", chunk_length=str(CHUNK_LENGTH)),
        label=f"SAC-PQL tuned (K=9, lambda 0.33, C={CHUNK_LENGTH})",
    ),
)

WALKER_TUNED = Preset(
    name="walker-tuned",
    description=(
        "The confirmation of the Walker2d-v5 trace-only Optuna studies (benchmarks/walker-tuned): each study's best "
        "configuration (SAC-T4 K=5 lambda 0.7 paper proxy with chunks of 8, SB3's SAC n_steps=9, SAC-PQL K=9 lambda "
        "0.33 with chunks of 8) on 5 seeds that no trial used (100-104), the walker preset's budget and protocol "
        "(100k env steps, evaluation every 5k steps over 10 episodes, checkpoints every 10k steps, torch's fused Adam); "
        "analyse together with the walker preset's runs."
    ),
    variants=WALKER_TUNED_VARIANTS,
    envs=WALKER.envs,
    seeds=(100, 101, 102, 103, 104),
    t4=("sac_t4_tuned",),
    baselines=("sac_tuned", "sac_pql_tuned"),
)


def _build_presets() -> dict[str, Preset]:
    """The presets for the operators registered now (``quick`` and ``paper`` include every registered operator)."""
    quick_variants = _operators("sac")
    paper_variants = _operators("sac") + _operators("td3")
    return {
        "quick": Preset(
            name="quick",
            description=(
                "CPU-sized: Pendulum-v1 (4k steps) and InvertedPendulum-v5 (6k steps), 3 seeds, the seven SAC configurations "
                "(one-step SAC, SB3's n_steps=5 SAC, nstep, Peng's Q(lambda), Retrace, T4 with each disagreement proxy), "
                "YAML hyperparameters unchanged (budgets only). Measured: 52 minutes with 2 workers on a shared 2-core CPU."
            ),
            variants=quick_variants,
            envs=(
                EnvBudget("Pendulum-v1", steps=4_000, eval_freq=500, eval_episodes=5),
                EnvBudget("InvertedPendulum-v5", steps=6_000, eval_freq=1_000, eval_episodes=5),
            ),
            seeds=(0, 1, 2),
            **_split(quick_variants),
        ),
        "ablation": Preset(
            name="ablation",
            description=(
                "CPU-sized cap-length ablation (Figure 1a): cap_length in {3, 5, 10, 20} for SAC-T4, SAC-PQL and SAC-nstep "
                "on Pendulum-v1 (4k steps) and InvertedPendulum-v5 (6k steps), 3 seeds (72 runs, about 70-90 minutes with 2 "
                "workers on a 2-core CPU by the estimate below; likely 2-3 hours on a shared one, as quick ran ~2.4x slower)."
            ),
            variants=cap_variants("sac"),
            envs=(
                EnvBudget("Pendulum-v1", steps=4_000, eval_freq=500, eval_episodes=5),
                EnvBudget("InvertedPendulum-v5", steps=6_000, eval_freq=1_000, eval_episodes=5),
            ),
            seeds=(0, 1, 2),
            t4=("sac_t4_cap5",),
            baselines=("sac_pql_cap5", "sac_nstep_cap5"),
        ),
        "hopper": Preset(
            name="hopper",
            description=(
                "The paper's Figure 4 comparison sized for a 2-core CPU: Hopper-v5 with the packaged MuJoCo hyperparameters "
                "(Tables 2-3: batch 100, lr 1e-3, learning_starts 10000, K=5, lambda 0.7), 40k env steps, 5 seeds, evaluation "
                "every 2k steps (5 episodes); one-step SAC, SB3's SAC n_steps=5, SAC-PQL, SAC-Retrace, SAC-T4 with each "
                "proxy; every variant with torch's fused Adam."
            ),
            variants=tuple(v for v in _operators("sac") if v.name in HOPPER_VARIANTS),
            envs=(HOPPER_BUDGET,),
            seeds=(0, 1, 2, 3, 4),
            t4=("sac_t4", "sac_t4_coupling"),
            baselines=("sac", "sac_n5", "sac_pql", "sac_retrace"),
        ),
        "hopper-ablation": Preset(
            name="hopper-ablation",
            description=(
                "Cap-length ablation on Hopper-v5 (Figure 1a): K in {3, 10, 20} for SAC-T4 (paper proxy), SAC-PQL and "
                "SB3's SAC n_steps=K, the hopper preset's hyperparameters, 3 seeds, 30k env steps (at 40k, `list` priced it "
                "at ~6.3 core-hours from the first finished hopper runs, with T4 and PQL at K/5 times their K=5 cost); "
                "K=5 comes from the hopper runs, read at 30k steps (analyse both presets together: the ablation compares "
                "every K at the shortest budget)."
            ),
            variants=_hopper_ablation(),
            envs=(dataclasses.replace(HOPPER_BUDGET, steps=30_000),),
            seeds=(0, 1, 2),
        ),
        "sparse": SPARSE,
        "sparse-catch": SPARSE_CATCH,
        "walker": WALKER,
        "walker-td3": WALKER_TD3,
        "walker-tuned": WALKER_TUNED,
        "hopper-chunks": HOPPER_CHUNKS,
        "paper": Preset(
            name="paper",
            description=(
                "The paper's protocol (Section 5, Appendix D.1): Hopper, HalfCheetah, Walker2d, Ant, Humanoid "
                "(-v5) at 1M steps, 10 seeds, SAC and TD3 backbones with one-step, SB3 n_steps=5, nstep, PQL, "
                "Retrace and T4 (both proxies), plus the SAC cap-length ablation (cap 3, 10, 20 for t4, pql and "
                "nstep; cap 5 is the main runs) on Hopper-v5; evaluation every 5000 steps, 10 episodes. See "
                "estimate_cost() for its price."
            ),
            variants=paper_variants + tuple(v for v in cap_variants("sac") if not v.name.endswith("cap5")),
            envs=tuple(EnvBudget(env, steps=1_000_000, eval_freq=5_000, eval_episodes=10) for env in MUJOCO),
            seeds=tuple(range(10)),
            **_split(paper_variants),
        ),
    }


#: Preset name -> preset.
PRESETS: Mapping[str, Preset] = RegistryView(_build_presets, "PRESETS")

#: The paper preset's cap ablation runs on Hopper only (Figure 1a); the runner skips these variants elsewhere.
ENV_ONLY: dict[str, dict[str, tuple[str, ...]]] = {
    "paper": {v.name: ("Hopper-v5",) for v in cap_variants("sac") if not v.name.endswith("cap5")},
}


def get_preset(name: str) -> Preset:
    if name not in PRESETS:
        raise KeyError(f"Unknown preset {name!r}: expected one of {sorted(PRESETS)}")
    return PRESETS[name]


#: Measured single-thread env steps/s on this project's 2-core Xeon (benchmarks/speed.md, Hopper-v5, batch 100,
#: net [256, 256], one gradient step per env step), used by :func:`estimate_cost`.
STEPS_PER_SECOND = {
    "sac": 110.8,
    "sac_n5": 114.1,
    "sac_nstep": 100.1,
    "sac_pql": 81.0,
    "sac_retrace": 70.2,
    "sac_t4": 70.5,
    "sac_t4_coupling": 81.2,
    "td3": 180.0,
    "td3_n5": 174.7,
    "td3_nstep": 148.5,
    "td3_pql": 118.8,
    "td3_retrace": 93.3,
    "td3_t4": 99.5,
    "td3_t4_coupling": 98.1,
}


def runs_of(preset: Preset) -> list[tuple[Variant, EnvBudget, int]]:
    """Every (variant, env, seed) of a preset, seed-major (a partial benchmark holds complete seeds first)."""
    only = ENV_ONLY.get(preset.name, {})
    runs = []
    for seed in preset.seeds:
        for budget in preset.envs:
            for variant in preset.variants:
                if variant.name in only and budget.env not in only[variant.name]:
                    continue
                runs.append((variant, budget, seed))
    return runs


def estimate_cost(preset: Preset, humanoid_factor: float = 1.6, eval_overhead: float = 1.05) -> dict[str, float]:
    """
    Rough CPU cost of a preset: sum over its runs of ``steps / steps_per_second`` of the variant (Hopper-v5 speeds of
    benchmarks/speed.md on one core; cap-ablation variants at their operator's speed, times ``cap/5`` for the
    operators whose cost grows with the segment), Humanoid ``humanoid_factor`` times slower, plus ``eval_overhead``.

    :return: ``{"runs", "env_steps", "core_hours"}``
    """
    seconds = 0.0
    runs = runs_of(preset)
    for variant, budget, _ in runs:
        base = variant.name.split("_cap")[0]
        speed = STEPS_PER_SECOND.get(base, STEPS_PER_SECOND.get(variant.algo, 80.0))
        if "_cap" in variant.name:
            cap = int(variant.name.split("_cap")[1])
            speed = speed / max(1.0, cap / 5)
        factor = humanoid_factor if budget.env.startswith("Humanoid") else 1.0
        seconds += budget.steps / speed * factor * eval_overhead
    return {"runs": len(runs), "env_steps": float(sum(b.steps for _, b, _ in runs)), "core_hours": seconds / 3600}
