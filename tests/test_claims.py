"""
Every claim sentence of the README's results, ``docs/results.rst`` and the benchmark READMEs and notes states the
reading it cites, and cites one.

A sentence cites a reading with a marker naming its id, ``<report>:<key>``: ``<!-- claim walker:strong:sac_t4 -->``
in Markdown, ``[walker:strong:sac_t4]`` in reStructuredText. The report is a folder under ``benchmarks/``; the key is
a row of its ``claims.csv`` (``benchmarks/walker/claims.py``), or ``<score>:<x>><y>`` for the probability of
improvement P(X > Y) in its ``probability_of_improvement.csv`` (``<score>:<y>><x>`` reads it the other way round; a
pattern with ``*`` cites every pair it matches, which must all read alike), or
``<score>:<statistic>:<variant>`` for an aggregate of its ``aggregates.csv``.

Further keys: ``trace:<variant>`` (``@<env>`` where the report has several) for "the truncation length
contracts", read on the 95% bands of ``trace_length.csv`` (supported when the last interval's band lies below the
first's, contradicted above); ``ablation:<operator>:<score>`` for "longer caps degrade" in ``cap_ablation.csv``
(supported when K = 20's CI lies below K = 3's, contradicted above); ``@<support>/<contradict>`` after an aggregate's
variant for a rule on it (supported when its CI lies above ``support``, contradicted below ``contradict``).

What is checked, per marker: the sentence's reading word nearest before the marker (else the first after it) says
what the committed reading says (``supported``/``better``: "supported", "beats", "better", "leads", "ahead", "above";
``contradicted``/``worse``: "contradicted", "worse", "below", "loses", "behind", "trails"; ``undecided``: "undecided",
"cannot separate", "cannot tell", "ties", "contain(s/ing) 0.5", "no measurable"), never negated; a sentence without
such a word only cites numbers. The last interval ``v [low, high]`` before the marker, if any since the previous one,
is the committed one to two decimals. And every sentence that states a reading ("supported", "contradicted",
"undecided", "beats", "leads"; a rule, with "if", excepted) carries a marker.
"""

from __future__ import annotations

import re
from fnmatch import fnmatch
from functools import cache
from pathlib import Path

import pandas as pd
import pytest

ROOT = Path(__file__).resolve().parents[1]
BENCHMARKS = ROOT / "benchmarks"
MARKER = re.compile(r"<!-- claim (?P<md>[^\s>]+(?:>[^\s>]+)?) -->|(?<!`)\[(?P<rst>[\w/.-]+:[^\]\s]+)\]")
POSITIVE, NEGATIVE, UNDECIDED = "positive", "negative", "undecided"
CLASSES = {
    "supported": POSITIVE,
    "better": POSITIVE,
    "contradicted": NEGATIVE,
    "worse": NEGATIVE,
    "undecided": UNDECIDED,
}
WORDS = [  # phrases first: "cannot separate" is a reading, not a negated "separate"
    (r"cannot separate|cannot tell|contains? 0\.5|containing 0\.5|no measurable", UNDECIDED),
    (r"undecided|ties|tie|tied", UNDECIDED),
    (r"supported|beats|beat|better|leads|lead|ahead|above", POSITIVE),
    (r"contradicted|worse|below|loses|lose|behind|trails", NEGATIVE),
]
VERB = re.compile("|".join(rf"(?P<g{i}>\b(?:{words})\b)" for i, (words, _) in enumerate(WORDS)), re.IGNORECASE)
NEGATION = re.compile(r"\b(?:not|never|no|n't)\s+(?:\w+\s+)?$", re.IGNORECASE)
STATES = re.compile(r"\b(?:supported|contradicted|undecided|beats|leads)\b", re.IGNORECASE)
CHANGE = re.compile(r"(\d+\.\d{1,2}) -> (\d+\.\d{1,2})")
INTERVAL = re.compile(r"(-?\d+\.\d\d) \[(-?\d+\.\d\d), (-?\d+\.\d\d)\]")
BOUNDARY = re.compile(r"(?<=[.!?])\**\s+(?=[A-Z(\"`*\[<])|(?<=;)\s+|\n\s*\n|\n\s*[-*] ")


def claim_files() -> list[Path]:
    files = [ROOT / "README.md", ROOT / "docs" / "results.rst"]
    for name in ("README.md", "notes.md"):
        files += sorted(BENCHMARKS.rglob(name))
    return files


def results_text(path: Path) -> str:
    """The text that states results: the README's "Results" section; every other file whole."""
    text = path.read_text()
    if path == ROOT / "README.md":
        return text.split("\n## Results\n", 1)[1].split("\n## ", 1)[0]
    return text


def sentences(text: str) -> list[tuple[str, str, str, str]]:
    """
    ``(before, after, key, clause)`` per marker, and ``(sentence, "", "", "")`` for a sentence without one: the
    markers are cut out, each belongs to the sentence its text follows (a marker right after a sentence's end, only
    spaces between, to that sentence), ``before`` and ``after`` are that sentence on either side of it and ``clause``
    the text since the sentence's previous marker (spaces collapsed).
    """
    parts, markers, position = [], [], 0
    for match in MARKER.finditer(text):
        parts.append(text[position : match.start()])
        markers.append((sum(map(len, parts)), match["md"] or match["rst"]))
        position = match.end()
    parts.append(text[position:])
    joined = "".join(parts)
    spans, start = [], 0
    for match in BOUNDARY.finditer(joined):
        spans.append((start, match.start()))
        start = match.end()
    spans.append((start, len(joined)))
    cited: dict[int, list[tuple[int, str]]] = {}
    for at, key in markers:
        while at > 0 and joined[at - 1].isspace():
            at -= 1
        starts = [first for first, _ in spans[1:]] + [len(joined) + 1]  # up to the next sentence's start
        index = next(i for i, ((first, _), following) in enumerate(zip(spans, starts, strict=True)) if at < following)
        cited.setdefault(index, []).append((min(at, spans[index][1]), key))
    out = []
    for index, (first, last) in enumerate(spans):
        previous = first
        for at, key in cited.get(index, []):
            clause = _collapse(joined[previous:at])  # since the previous marker of the sentence
            out.append((_collapse(joined[first:at]), _collapse(joined[at:last]), key, clause))
            previous = at
        if index not in cited:
            out.append((_collapse(joined[first:last]), "", "", ""))
    return out


def _collapse(text: str) -> str:
    return re.sub(r"\s+", " ", text).strip()


@cache
def csv(path: Path) -> pd.DataFrame:
    return pd.read_csv(path, comment="#")


class Reading:
    """What a marker cites: a reading class (None: numbers only), an interval ``(value, low, high)`` and a change
    ``(first, last)``, each None where it has none."""

    def __init__(self, cls=None, interval=None, change=None):
        self.cls, self.interval, self.change = cls, interval, change


def reading_of(key: str) -> Reading:
    """The committed reading a marker id names; fails for an id that names nothing."""
    report, _, name = key.partition(":")
    folder = BENCHMARKS / report
    assert folder.is_dir(), f"{key}: no report benchmarks/{report}"
    claims = folder / "claims.csv"
    if claims.exists():
        rows = csv(claims).set_index("id")
        if name in rows.index:
            row = rows.loc[name]
            if name.startswith("contracts:"):  # value: the change; low and high: the first and last interval means
                return Reading(CLASSES[row.reading], change=(row.low, row.high))
            numbers = None if pd.isna(row.value) else (row.value, row.low, row.high)
            return Reading(CLASSES[row.reading], interval=numbers)
    parts = name.split(":")
    if parts[0] == "trace" and len(parts) == 2:  # the claim that the truncation length contracts, on its bands
        variant, _, env = parts[1].partition("@")
        trace = csv(folder / "trace_length.csv")
        rows = trace[(trace.tag == "train/trace_length") & (trace.variant == variant) & ((trace.env == env) | (not env))]
        assert rows.env.nunique() == 1, f"{key}: name one env of {sorted(set(rows.env))} (trace:{variant}@ENV)"
        rows = rows.sort_values("step_bin_end")
        first, last = rows.iloc[0], rows.iloc[-1]
        found = NEGATIVE if last.ci_low > first.ci_high else POSITIVE if last.ci_high < first.ci_low else UNDECIDED
        return Reading(found, change=(first["mean"], last["mean"]))
    if len(parts) == 2 and ">" in parts[1] and "*" in name:  # every pair the pattern matches, all read alike
        score, (x, y) = parts[0], parts[1].split(">")
        poi = csv(folder / "probability_of_improvement.csv")
        rows = poi[
            [fnmatch(s, score) and fnmatch(a, x) and fnmatch(b, y) for s, a, b in zip(poi.score, poi.x, poi.y, strict=True)]
        ]
        assert len(rows), f"{key}: matches no pair of {folder.name}/probability_of_improvement.csv"
        found = {POSITIVE if r.ci_low > 0.5 else NEGATIVE if r.ci_high < 0.5 else UNDECIDED for r in rows.itertuples()}
        assert len(found) == 1, f"{key}: its {len(rows)} pairs do not all read alike: cite them one by one"
        return Reading(found.pop())
    if len(parts) == 2 and ">" in parts[1]:
        score, (x, y) = parts[0], parts[1].split(">")
        poi = csv(folder / "probability_of_improvement.csv")
        for first, second, flipped in ((x, y, False), (y, x, True)):
            rows = poi[(poi.score == score) & (poi.x == first) & (poi.y == second)]
            if len(rows):
                row = rows.iloc[0]
                value, low, high = row.p_x_better, row.ci_low, row.ci_high
                if flipped:
                    value, low, high = 1 - value, 1 - high, 1 - low
                found = POSITIVE if low > 0.5 else NEGATIVE if high < 0.5 else UNDECIDED
                return Reading(found, interval=(value, low, high))
        raise AssertionError(f"{key}: no P({x} > {y}) on the {score} score in {folder.name}/probability_of_improvement.csv")
    if parts[0] == "ablation" and len(parts) == 3:  # "longer caps degrade": K = 20's CI below K = 3's
        operator, score = parts[1], parts[2]
        ablation = csv(folder / "cap_ablation.csv")
        rows = ablation[ablation.operator == operator].set_index("cap_length")
        assert {3, 20} <= set(rows.index), f"{key}: no K = 3 and K = 20 of {operator} in {folder.name}/cap_ablation.csv"
        short, long = rows.loc[3], rows.loc[20]
        low, high = f"{score}_ci_low", f"{score}_ci_high"
        found = POSITIVE if long[high] < short[low] else NEGATIVE if long[low] > short[high] else UNDECIDED
        return Reading(found)
    if len(parts) == 3:
        score, statistic, variant = parts
        variant, _, rule = variant.partition("@")  # @SUPPORT/CONTRADICT: supported above, contradicted below
        aggregates = csv(folder / "aggregates.csv")
        rows = aggregates[(aggregates.score == score) & (aggregates.statistic == statistic) & (aggregates.variant == variant)]
        assert len(rows), f"{key}: no {statistic} of {variant} on the {score} score in {folder.name}/aggregates.csv"
        row = rows.iloc[0]
        found = None
        if rule:
            support, contradict = (float(bound) for bound in rule.split("/"))
            found = POSITIVE if row.ci_low > support else NEGATIVE if row.ci_high < contradict else UNDECIDED
        return Reading(found, interval=(row.point, row.ci_low, row.ci_high))
    raise AssertionError(f"{key}: not a row of {folder.name}/claims.csv, a pair score:x>y, trace:variant or an aggregate")


def verb_class(text: str, last: bool = True) -> tuple[str, str] | None:
    """The class of the last (or first) reading word of ``text`` and the word (None: none); a negated one fails."""
    found = None
    for match in VERB.finditer(text):
        group = next(name for name, value in match.groupdict().items() if value)
        found = (WORDS[int(group[1:])][1], match[0], match.start())
        if not last:
            break
    if found is None:
        return None
    cls, word, start = found
    assert not NEGATION.search(text[:start]), f"negated reading word {word!r}: say the reading instead"
    return cls, word


CITED = [
    (path, before, after, key, clause)
    for path in claim_files()
    for before, after, key, clause in sentences(results_text(path))
    if key
]


def test_the_claim_files_cite_readings():
    assert len(CITED) > 40
    assert {path.name for path, *_ in CITED} >= {"README.md", "results.rst", "notes.md"}


@pytest.mark.parametrize(
    "path, before, after, key, clause", CITED, ids=[f"{path.relative_to(ROOT)}:{key}" for path, _, _, key, _ in CITED]
)
def test_each_claim_sentence_states_the_reading_it_cites(path, before, after, key, clause):
    check(path.name, before, after, key, clause)


def check(name: str, before: str, after: str, key: str, clause: str) -> None:
    """The sentence around one marker says the reading ``key`` names, with its numbers (module docstring)."""
    cited = reading_of(key)
    sentence = f"{before} <{key}> {after}"
    if cited.cls is not None:
        found = verb_class(before) or verb_class(after, last=False)
        if found is not None:
            assert found[0] == cited.cls, f"{name}: {sentence!r} says {found[1]!r} where {key} reads {cited.cls}"
    intervals = INTERVAL.findall(clause)
    if cited.interval is not None and intervals:
        shown = intervals[-1]
        value, low, high = cited.interval
        assert shown == (f"{value:.2f}", f"{low:.2f}", f"{high:.2f}"), (
            f"{name}: {sentence!r} shows {shown} where {key} is {value:.2f} [{low:.2f}, {high:.2f}]"
        )
    changes = CHANGE.findall(clause)
    if cited.change is not None and changes:
        shown, digits = changes[-1], len(changes[-1][0].split(".")[1])
        first, last = (f"{v:.{digits}f}" for v in cited.change)
        assert shown == (first, last), f"{name}: {sentence!r} shows {shown} where {key} is {first} -> {last}"


def check_text(text: str) -> None:
    for before, after, key, clause in sentences(text):
        if key:
            check("text", before, after, key, clause)


@pytest.mark.parametrize(
    "text, message",
    [
        # the reading word, the numbers and the id are each what a sentence can get wrong
        ("T4 is strong: supported <!-- claim walker:strong:sac_t4 -->.", "says 'supported' where walker:strong:sac_t4"),
        ("T4 ties `n_steps=5` <!-- claim walker:final:sac_t4>sac_n5 -->.", "says 'ties'"),
        ("T4 is worse, 0.04 [0.00, 0.60] <!-- claim walker:final:sac_t4>sac_n5 -->.", "shows ('0.04', '0.00', '0.60')"),
        ("The CI is undecided, 0.32 [0.00, 0.68] <!-- claim walker:final:sac_t4>sac_n5 -->.", "says 'undecided'"),
        ("`n_steps=5` is worse than T4 [walker:final:sac_n5>sac_t4].", "says 'worse'"),  # read the other way round
        ("Its length contracts: supported, 4.55 -> 4.54 <!-- claim walker:contracts:sac_t4 -->.", "says 'supported'"),
        ("The contraction is undecided, 4.55 -> 4.45 <!-- claim walker:contracts:sac_t4 -->.", "shows ('4.55', '4.45')"),
        ("T4 does not beat SAC <!-- claim walker:final:sac_t4>sac -->.", "negated reading word 'beat'"),
        ("Undecided <!-- claim walker:final:sac_t4>td3 -->.", "no P(sac_t4 > td3)"),
        ("Undecided <!-- claim nowhere:final:a>b -->.", "no report benchmarks/nowhere"),
        ("All undecided <!-- claim walker:final:*>* -->.", "do not all read alike"),
        ("All undecided <!-- claim hopper:auc:*>sac -->.", "says 'undecided' where hopper:auc:*>sac reads positive"),
    ],
)
def test_a_sentence_that_says_another_reading_fails(text, message):
    with pytest.raises(AssertionError, match=re.escape(message)):
        check_text(text)


def test_a_sentence_that_says_its_reading_passes():
    check_text(
        "T4 is contradicted <!-- claim walker:strong:sac_t4 --> (P(T4 > `n_steps=5`) = 0.04 [0.00, 0.24]\n"
        "<!-- claim walker:final:sac_t4>sac_n5 -->), and `n_steps=5` beats it [walker:final:sac_n5>sac_t4]; "
        "undecided, 4.55 -> 4.54 <!-- claim walker:contracts:sac_t4 -->."
    )
    assert not states_a_reading("T4 is *supported* if its CI lies above 0.5.")  # a rule
    assert states_a_reading("T4 leads.")


def states_a_reading(sentence: str) -> bool:
    """A sentence that says a reading (a rule, with "if" or an italic reading, says how one is made)."""
    rule = " if " in sentence or re.search(r"(?<!\*)\*(?:supported|contradicted|undecided)\*(?!\*)", sentence)
    return bool(STATES.search(sentence)) and not rule


@pytest.mark.parametrize("path", claim_files(), ids=lambda path: str(path.relative_to(ROOT)))
def test_every_sentence_stating_a_reading_cites_one(path):
    missing = [text for text, _, key, _ in sentences(results_text(path)) if not key and states_a_reading(text)]
    assert not missing, f"{path.relative_to(ROOT)}: sentences that state a reading without citing it: {missing}"
