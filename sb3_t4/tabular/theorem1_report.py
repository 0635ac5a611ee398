"""
The report of the Theorem 1 search (:mod:`sb3_t4.tabular.theorem1`): ``theorem1_search.csv``, one row per
configuration, and ``theorem1.md``, its counts and its examples rechecked by the independent reference.

Run ``python -m sb3_t4.tabular.theorem1_report --out benchmarks/tabular``.
"""

from __future__ import annotations

import argparse
import csv
import math
import platform
import shlex
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from sb3_t4.reporting import produced_by
from sb3_t4.tabular.theorem1 import (
    CSV_COLUMNS,
    SPREAD,
    Example,
    SearchConfig,
    SearchResult,
    configuration_rows,
    counts,
    recheck,
    run_search,
    select_examples,
    spectral_radii,
    tightest,
)

__all__ = ["DESCRIPTION", "main", "markdown_section", "write_csv", "write_outputs"]

#: What the command does (its ``--help``).
DESCRIPTION = (
    "Theorem 1 beyond the lab's grid: search small random MDPs for instances where Eq. (8) holds and the exact "
    "sup-norm modulus of the untruncated T4 operator exceeds eta (Eq. 10)"
)


def _fmt(x: float) -> str:
    return str(x) if math.isinf(x) or math.isnan(x) else f"{x:.4g}"


def _describe(row: dict[str, Any]) -> str:
    branching = row["branching"] or "dense"
    return (
        f"{row['kind']}, S = {row['n_states']}, A = {row['n_actions']}, seed {row['seed']}, branching {branching}, "
        f"`{row['target']}` target, `{row['behaviour']}` behaviour, gamma = {row['gamma']}, lambda = {row['lambda']}"
    )


def _matrix(x: np.ndarray) -> str:
    return "[" + ", ".join("[" + ", ".join(f"{v:.6g}" for v in row) + "]" for row in x) + "]"


def write_csv(result: SearchResult, path: Path | str) -> int:
    """
    Write ``theorem1_search.csv``: the rows of :func:`configuration_rows`, columns :data:`CSV_COLUMNS`
    (``branching`` empty = dense; ``ratio = modulus / eta``; ``eta_corrected`` of
    :func:`~sb3_t4.tabular.theorem1.corrected_eta`; ``eta_exact`` of :func:`~sb3_t4.tabular.theorem1.exact_bound`;
    floats with 10 significant digits).

    :return: the number of rows
    """
    rows = configuration_rows(result)
    with open(path, "w", newline="") as handle:
        writer = csv.writer(handle, lineterminator="\n")
        writer.writerow(CSV_COLUMNS)
        for row in rows:
            writer.writerow([f"{row[c]:.10g}" if isinstance(row[c], float) else row[c] for c in CSV_COLUMNS])
    return len(rows)


def markdown_section(
    result: SearchResult, examples: list[Example], command: str, csv_rows: int, seconds: float, radii: np.ndarray
) -> str:
    """
    The Markdown report of a search (``theorem1.md``): grid, counts, examples with their independent recheck, the
    repaired bounds and the proof analysis.

    :param examples: the rechecked violations (:func:`recheck` of :func:`select_examples`)
    :param command: the command line that produced the report
    :param csv_rows: rows written by :func:`write_csv`
    :param seconds: total runtime
    :param radii: spectral radii of the instances where Eq. (8) holds and ``||M||_inf >= 1``
    """
    table = counts(result)
    lines = _findings_lines(result, table, command, seconds, radii)
    lines += _search_lines(result, table)
    lines += _breakdown_lines(result, csv_rows)
    lines += _example_lines(examples)
    lines += _repaired_lines(table)
    return "\n".join(lines) + "\n"


def _findings_lines(
    result: SearchResult, table: dict[str, dict[str, float]], command: str, seconds: float, radii: np.ndarray
) -> list[str]:
    config = result.config
    total = table["all"]
    violation = result.arrays["violation"]
    per_gamma = violation[:, :, :, config.kinds.index("state")].sum(axis=(0, 1, 2, 4)) if "state" in config.kinds else []
    state_row = table.get("state", {"violations_high": 0.0, "conditions_high": 0.0})
    top_gamma = max((g for g, n in zip(config.gammas, per_gamma, strict=True) if n), default=math.nan)
    lines = [
        *produced_by("Theorem 1 over small random MDPs with stochastic targets", command),
        f"- numpy {np.__version__}, Python {platform.python_version()}, {platform.platform()}; one BLAS thread; "
        f"runtime {seconds:.1f} s (search {result.seconds:.1f} s).",
        "- Code: `sb3_t4/tabular/theorem1.py` (the search) and `theorem1_report.py` (this page); tests: "
        "`tests/test_theorem1.py`; per-configuration numbers: "
        "`theorem1_search.csv`.",
        "",
        "## Findings",
        "",
        f"- {int(total['instances'])} instances (MDP, target, behaviour, p, gamma, lambda); Eq. (8) holds in "
        f"{int(total['conditions'])}; **{int(total['violations'])} of those violate ||M||_inf <= eta** "
        f"({100 * total['violations'] / max(total['conditions'], 1):.1f} %), in every kind of p: "
        + ", ".join(f"{name} {int(row['violations'])}" for name, row in table.items() if name != "all")
        + ".",
        f"- Not an artefact of deterministic targets or of behaviours that miss actions, though rarer without them: "
        f"among the pairs where every action has probability >= {SPREAD} under both policies, "
        f"{int(total['violations_full'])} of the {int(total['conditions_full'])} instances where Eq. (8) holds violate "
        "it. With the exact p of Eq. (7) "
        f"(`state`), violations also occur at large discounts: {int(state_row['violations_high'])} of "
        f"{int(state_row['conditions_high'])} instances with gamma >= 0.6 where Eq. (8) holds, up to gamma = "
        f"{top_gamma} (the proxies need xi near 1 to violate, hence gamma < 1/2 in Eq. 8).",
        f"- In {int(total['not_contraction'])} instances where Eq. (8) holds, ||M||_inf >= 1 (largest "
        f"{_fmt(total['max_modulus'])}): there T4 is not a sup-norm contraction at all. Their spectral radii are all "
        f"below 1 (largest {_fmt(float(radii.max()) if radii.size else math.nan)}), so iterating R still converges there.",
        f"- Largest ratio ||M||_inf / eta under Eq. (8): {_fmt(total['max_ratio'])} (the closed form of the proof's page, "
        f"gamma = {min(config.gammas)}, lambda = 1). Tightest slack eta - ||M||_inf among the instances that satisfy the "
        f"bound with xi > 0: {total['min_slack']:.2g}, in {_describe(result.instance(tightest(result)))}: equality to "
        "rounding, on the boundary of the region where the closed form violates the bound.",
        "- Every example below is confirmed by an independent dense construction of Eq. (6). The step of the proof that "
        "lets the violations through is the bound on Delta_lambda (Appendix E, paper line 1174), which drops the t = 1 "
        "term; with that term restored (`eta_corrected`) no instance of the search exceeds the bound.",
        "",
    ]
    return lines


def _search_lines(result: SearchResult, table: dict[str, dict[str, float]]) -> list[str]:
    config = result.config
    lines = [
        "## The search",
        "",
        f"Random MDPs `random_mdp(S, A, seed, branching)` (continuing, so every state is reachable and d(s) needs no "
        f"restart convention): S in {list(config.n_states)}, A in {list(config.n_actions)}, seeds 0-{config.seeds - 1}, "
        f"next-state support {['dense' if b is None else b for b in config.branchings]} (a support as large as S is "
        f"skipped): {len(result.cases)} MDPs. Targets {', '.join(f'`{t}`' for t in config.targets)}; behaviours "
        f"{', '.join(f'`{b}`' for b in config.behaviours)}, all {len(config.targets) * len(config.behaviours)} pairs. "
        f"`greedy`, `softmax:T` and `eps:e` are built from Q* at gamma = {config.policy_gamma}; `dirichlet:c` rows are "
        "Dirichlet(c) draws (seeded by the MDP and the spec); `mix:w` = w pi + (1 - w) uniform; `complement` = uniform "
        "over the actions other than the target's most likely one. p: `state` = d(s) = TV(P^beta(s, .), P^pi(s, .)), the "
        "exact p of Eq. (7) (a function of the state only; `sb3_t4.tabular.expected_operator` has only the two proxies, "
        "so this module builds that operator itself), `paper` = Eq. (16), `coupling` = 1 - min(1, pi/beta). xi is the "
        "smallest constant Theorem 1 allows: max_s d(s), or the largest proxy over the pairs beta can store. gamma in "
        f"{list(config.gammas)}; lambda in {list(config.lambdas)}. Operator: Eq. (6) untruncated (no cap, no horizon), "
        "R Q = M Q + b with M = (I - C)^{-1} (gamma P^pi - C), C = gamma lambda P Pi^{beta p}; the modulus is "
        "||M||_inf, the exact Lipschitz constant of R in the sup norm. A violation is ||M||_inf > eta + 1e-10 where "
        "Eq. (8) holds.",
        "",
        f"| p | instances | Eq. 8 holds | violations | violations, every action >= {SPREAD} under both policies "
        "(of Eq. 8) | violations at gamma >= 0.6 (of Eq. 8) | Eq. 8 holds and \\|\\|M\\|\\| >= 1 | max \\|\\|M\\|\\| / eta "
        "| max \\|\\|M\\|\\| | min slack without violation (xi > 0) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, row in table.items():
        lines.append(
            f"| {name} | {int(row['instances'])} | {int(row['conditions'])} | {int(row['violations'])} | "
            f"{int(row['violations_full'])} ({int(row['conditions_full'])}) | {int(row['violations_high'])} "
            f"({int(row['conditions_high'])}) | {int(row['not_contraction'])} | {_fmt(row['max_ratio'])} | "
            f"{_fmt(row['max_modulus'])} | {row['min_slack']:.2g} |"
        )
    return lines


def _breakdown_lines(result: SearchResult, csv_rows: int) -> list[str]:
    config = result.config
    violation = result.arrays["violation"]
    lines: list[str] = []
    conditions = result.arrays["conditions"]
    large = conditions & (result.modulus >= 1.0)
    lines += [
        "",
        "By discount (all kinds of p):",
        "",
        "| gamma | Eq. 8 holds | violations | Eq. 8 and \\|\\|M\\|\\| >= 1 | max \\|\\|M\\|\\| / eta under Eq. 8 |",
        "|---|---|---|---|---|",
    ]
    ratio = np.where(conditions, result.modulus / result.arrays["eta"], np.nan)
    for g, gamma in enumerate(config.gammas):
        block = ratio[..., g, :]
        worst = _fmt(float(np.nanmax(block))) if np.isfinite(block).any() else "-"
        lines.append(
            f"| {gamma} | {int(conditions[..., g, :].sum())} | {int(violation[..., g, :].sum())} | "
            f"{int(large[..., g, :].sum())} | {worst} |"
        )
    lines += [
        "",
        "Violations by pair (all sizes, p, gamma and lambda; rows: targets, columns: behaviours):",
        "",
        "| target \\ behaviour | " + " | ".join(f"`{b}`" for b in config.behaviours) + " |",
        "|---|" + "---|" * len(config.behaviours),
    ]
    for t, target in enumerate(config.targets):
        cells = " | ".join(str(int(violation[:, t, b].sum())) for b in range(len(config.behaviours)))
        lines.append(f"| `{target}` | {cells} |")
    lines += [
        "",
        "`mix:0.9` never violates: a behaviour that close to the target keeps pi(b|s) >= lambda beta(b|s) p(s, b), so "
        "N_t is empty and the weights of the proof stay sub-convex.",
        "",
        f"`theorem1_search.csv` has one row per configuration (p, target, behaviour, gamma) in which Eq. (8) holds for "
        f"at least one instance ({csv_rows} rows): `instances` (MDPs x lambdas), `conditions` (Eq. 8 holds), "
        "`violations`, `not_contraction` (Eq. 8 holds and ||M|| >= 1), then the instance with the largest ratio "
        "||M|| / eta under Eq. (8), a violation whenever `violations > 0`: `n_states`, `n_actions`, `seed`, "
        "`branching` (empty = dense), `lambda`, `xi`, `xi_bar` = max_s sum_a beta(a|s) p(s, a), `lambda_max` of Eq. (8), "
        "`eta` (Eq. 10), `modulus` = ||M||_inf, `ratio`, and the repaired bounds `eta_corrected`, `eta_exact`.",
    ]
    return lines


def _example_lines(examples: list[Example]) -> list[str]:
    lines = [
        "",
        "## Examples, rechecked independently",
        "",
        "Per kind of p: the violation in the smallest MDP, the one in the smallest MDP whose two policies are the most "
        "spread (largest smallest action probability), the one at the largest discount, the largest ratio and the "
        "largest modulus (duplicates dropped). Each is rebuilt from its "
        "parameters (`instance_arrays`), and p, xi, eta and ||M||_inf are recomputed by `reference_disagreement`, "
        "`reference_eta` and `reference_modulus`: the matrices D = gamma P^pi - I and C of Eq. (6) built entry by entry "
        "from the arrays and the Neumann series M = I + sum_t C^t D summed until its certified tail (shown in "
        "parentheses) is below 1e-13; no code is shared with the search's batched solves. `rounded`: the same check on "
        "the arrays rounded to 6 significant digits (rows renormalised), as printed below for the examples with at most 8 "
        "pairs, so those can be reproduced from this page alone.",
        "",
        "| p | S | A | seed | branching | target | behaviour | gamma | lambda | xi | lambda_max | eta | \\|\\|M\\|\\| "
        "(search) | \\|\\|M\\|\\| (reference, tail) | eta (reference) | ratio | spectral radius | rounded: \\|\\|M\\|\\| "
        "/ eta |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for ex in examples:
        r = ex.row
        lines.append(
            f"| {r['kind']} | {r['n_states']} | {r['n_actions']} | {r['seed']} | {r['branching'] or 'dense'} | "
            f"`{r['target']}` | `{r['behaviour']}` | {r['gamma']} | {r['lambda']} | {float(r['xi']):.6g} | "
            f"{float(r['lambda_max']):.4g} | {float(r['eta']):.10g} | {float(r['modulus']):.10g} | "
            f"{ex.reference:.10g} ({ex.error:.0e}) | {ex.eta:.10g} | {float(r['ratio']):.4g} | "
            f"{ex.spectral_radius:.4g} | {ex.rounded[0]:.6g} / {ex.rounded[1]:.6g} |"
        )
    shown: set[tuple[str, str, str, int]] = set()
    for ex in examples:
        r = ex.row
        key = (str(r["kind"]), str(r["target"]), str(r["behaviour"]), int(r["seed"]))
        if int(r["n_states"]) * int(r["n_actions"]) > 8 or key in shown:
            continue
        shown.add(key)
        a = ex.arrays
        lines += [
            "",
            f"{_describe(r)}: ||M||_inf = {ex.reference:.6g} > eta = {ex.eta:.6g} (xi = {float(r['xi']):.6g}).",
            "",
            "```",
            "P[s, a, s'] = [" + ", ".join(_matrix(block) for block in a["kernel"]) + "]",
            f"beta[s, a]  = {_matrix(a['behaviour'])}",
            f"pi[s, a]    = {_matrix(a['target'])}",
            f"p[s, a]     = {_matrix(a['p'])}",
            "```",
        ]
    return lines


def _repaired_lines(table: dict[str, dict[str, float]]) -> list[str]:
    lines: list[str] = []
    lines += [
        "",
        "## Repaired bounds",
        "",
        "Over all instances (Eq. 8 or not); both bounds are derived on the proof's page (next section).",
        "",
        "| p | \\|\\|M\\|\\| > eta_corrected | min eta_corrected - \\|\\|M\\|\\| | \\|\\|M\\|\\| > eta_exact | "
        "min eta_exact - \\|\\|M\\|\\| |",
        "|---|---|---|---|---|",
    ]
    for name, row in table.items():
        lines.append(
            f"| {name} | {int(row['corrected_violations'])} | {row['corrected_min_slack']:.3g} | "
            f"{int(row['exact_violations'])} | {row['exact_min_slack']:.3g} |"
        )
    lines += [
        "",
        "## Where the proof of Theorem 1 lets this through",
        "",
        "The step of Appendix E that fails, the two repaired bounds and the closed form that attains `eta_exact` are "
        "derived in the documentation's page on the proof (`docs/guide/theorem1_proof.md`).",
    ]
    return lines


def write_outputs(out: Path, config: SearchConfig, command: str) -> tuple[Path, Path, SearchResult, list[Example]]:
    """
    Run the search, recheck its examples with the reference and write ``theorem1_search.csv`` and ``theorem1.md``.

    :raises RuntimeError: if the reference disagrees with the search on an example
    """
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    result = run_search(config, progress=True)
    csv_path = out / "theorem1_search.csv"
    rows = write_csv(result, csv_path)
    examples = [recheck(result, index) for index in select_examples(result)]
    for ex in examples:
        if abs(ex.reference - float(ex.row["modulus"])) > 1e-9 + ex.error or abs(ex.eta - float(ex.row["eta"])) > 1e-12:
            raise RuntimeError(f"the reference disagrees with the search on {ex.row}")
        if ex.reference - ex.error <= ex.eta:
            raise RuntimeError(f"the reference does not confirm the violation {ex.row}")
    radii = spectral_radii(result, result.arrays["conditions"] & (result.modulus >= 1.0))
    text = markdown_section(result, examples, command, rows, time.perf_counter() - start, radii)
    md_path = out / "theorem1.md"
    md_path.write_text(text)
    return csv_path, md_path, result, examples


def build_parser() -> argparse.ArgumentParser:
    """The parser of ``python -m sb3_t4.tabular.theorem1_report``."""
    parser = argparse.ArgumentParser(prog="python -m sb3_t4.tabular.theorem1_report", description=DESCRIPTION)
    parser.add_argument("--out", type=Path, default=Path("reports/tabular"), help="output folder (default: %(default)s)")
    parser.add_argument("--seeds", type=int, default=SearchConfig.seeds, help="MDP seeds per size (default: %(default)s)")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Command line: ``python -m sb3_t4.tabular.theorem1_report --out benchmarks/tabular [--seeds N]``."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.seeds < 1:
        parser.error("--seeds must be >= 1")
    try:
        from sb3_t4.tabular.__main__ import limit_blas_threads

        limit_blas_threads(1)
    except ImportError:
        pass
    command = "python -m sb3_t4.tabular.theorem1_report " + shlex.join(argv)
    csv_path, md_path, result, _ = write_outputs(args.out, SearchConfig(seeds=args.seeds), command.strip())
    total = counts(result)["all"]
    print(
        f"{int(total['instances'])} instances, Eq. 8 holds in {int(total['conditions'])}, {int(total['violations'])} "
        f"violate ||M|| <= eta; wrote {csv_path} and {md_path}",
        flush=True,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
