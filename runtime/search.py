"""The search over the ranked submaps: which submaps each round matches, when the search stops,
when the place rounds run, and which round answers (docs/architecture.md, step 3).

``SearchPolicy`` is the one rule. The runtime drives its rounds through ``run_search``, and
the calibration (``uppnet.calibrate``) replays recorded rounds through the same function, so
the two cannot drift apart.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Iterable, Protocol, TypeVar

from uppnet_runtime.config import MatchingConfig
from uppnet_runtime.errors import UppnetError

__all__ = ["Decision", "SearchPolicy", "run_search"]


class Decision(Protocol):
    """What the policy reads of a decided round (``uppnet_runtime.rounds.SearchRound``)."""

    registered: bool
    confidence: float | None
    source: str


Round = TypeVar("Round", bound=Decision)


@dataclass(frozen=True)
class SearchPolicy:
    """The search over the ranked submaps.

    Adaptive mode (``topk`` None, submaps on): match the ``first`` best submaps, decide, and while
    the answer does not stop the search match the next ``step``, up to ``max_submaps``; each
    round's winner is chosen among every submap tried so far. When no learned round registered,
    the place rounds run (the aligned places' poses, ``uppnet_runtime.rounds.place_rounds``).

    first: submaps of the first round (None: the model's ``submap_topk``). step: submaps per
    later round. max_submaps: the budget. stop_confidence: a registered round ends the search
    only with at least this confidence (None: any registered round ends it); one registered
    below it is kept and the search goes on, because a look-alike place in the first submaps
    can clear the acceptance threshold. stop_when_registered: False runs every round and only
    reports each decision (the calibration needs every round's evidence).
    topk: the fixed mode, exactly the ``topk`` best submaps in one round (the paper's; no
    place rounds). use_submaps: False = the whole map is one submap (the ablation without
    proposal). use_structured: False = no structured matching (the ablation). seed: RANSAC.
    """

    first: int | None = 1
    step: int = 3
    max_submaps: int = 9
    stop_confidence: float | None = 0.95
    stop_when_registered: bool = True
    topk: int | None = None
    use_submaps: bool = True
    use_structured: bool = True
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("step", "max_submaps", "first", "topk"):
            value = getattr(self, name)
            if value is not None and int(value) < 1:
                raise UppnetError(f"search: {name} must be >= 1, got {value}")
        if self.stop_confidence is not None and not 0.0 <= float(self.stop_confidence) <= 1.0:
            raise UppnetError(f"search: stop_confidence must lie in [0, 1], got "
                              f"{self.stop_confidence}")

    def replace(self, **changes) -> "SearchPolicy":
        return replace(self, **changes)

    @property
    def adaptive(self) -> bool:
        """Rounds of growing size (else one round of the fixed ``topk`` or the whole map)."""
        return self.topk is None and self.use_submaps

    def round_ends(self, available: int, matching: MatchingConfig) -> list[int]:
        """The cumulative number of submaps tried after each round, e.g. [1, 4, 7, 9] for first
        1, step 3, budget 9, never more than ``available``; one round in the fixed mode
        (min(topk or ``matching.submap_topk``, available); every submap without submaps)."""
        if not self.use_submaps:
            return [available]
        default_first = min(int(matching.submap_topk if self.topk is None else self.topk),
                            available)
        if not self.adaptive:
            return [default_first]
        budget = min(int(self.max_submaps), int(available))
        first = min(int(default_first if self.first is None else self.first), budget)
        ends = [first]
        while ends[-1] < budget:
            ends.append(min(ends[-1] + int(self.step), budget))
        return ends

    def stops(self, decided: Decision) -> bool:
        """Whether a decided round ends the search: registered, the policy stops at registered
        answers, and its confidence reaches ``stop_confidence`` (a decision without a
        confidence, uncalibrated, stops when registered)."""
        if not (decided.registered and self.stop_when_registered):
            return False
        return decided.confidence is None or self.stop_confidence is None \
            or decided.confidence >= self.stop_confidence

    def tries_places(self, decided: list[Decision]) -> bool:
        """Whether the place rounds run after the learned ``decided`` rounds: in the adaptive
        mode, when none registered (always when the policy reports every round)."""
        return self.adaptive and (not self.stop_when_registered
                                  or not any(d.registered for d in decided))

    @staticmethod
    def answer(decided: list[Decision]) -> int:
        """The index of the answering round: the registered one of highest confidence (the
        earliest among equals; a missing confidence counts as 0), else the last learned round
        (a refused place pose never answers: the user sees the learned search's last word)."""
        registered = [i for i, d in enumerate(decided) if d.registered]
        if registered:
            return max(registered, key=lambda i: (decided[i].confidence or 0.0, -i))
        learned = [i for i, d in enumerate(decided) if d.source == "matching"]
        return learned[-1] if learned else len(decided) - 1


def run_search(policy: SearchPolicy, learned: Iterable[Round],
               places: Iterable[Round]) -> tuple[list[Round], int]:
    """Decide rounds under ``policy``: the ``learned`` rounds until one stops the search, then,
    when the policy says so, the ``places`` rounds until one stops it. Both iterables are read
    lazily, so a round the search does not reach is never computed. Returns (the decided rounds
    in order, the index of the answering one)."""
    decided: list[Round] = []
    for round_ in learned:
        decided.append(round_)
        if policy.stops(round_):
            break
    if policy.tries_places(decided):
        for round_ in places:
            decided.append(round_)
            if policy.stops(round_):
                break
    return decided, policy.answer(decided)
