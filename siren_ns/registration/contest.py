"""When the candidate transforms disagree (the routes' results, RANSAC's runner-ups and, when none is trusted,
the best one's half-turns), they compete on depth agreement: the one figure that no route's correspondences can
inflate.

A symmetric floor, a repeated object or weak lifted features can give one route many correspondences that
agree with a wrong transform (the hard suite's plain pairs: 180° turns about the floor's normal, covering
2–6x the voxels the truth covers), while another route, or the runner-up, holds the right one with less
correspondence support. Rendered from views of each candidate's overlap, the right one draws the same depths
in both maps where the wrong one leaves objects floating over the other map's empty floor.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from siren_ns.geometry.metrics import rotation_error_deg
from siren_ns.geometry.sim3 import Sim3


@dataclass
class ContestConfig:
    """How distinct candidate transforms are decided between."""

    enabled: bool = True
    """Let distinct candidates compete (costs a depth check per candidate, only when they disagree)."""
    min_agreement: float = 0.7
    """A candidate is trusted over the correspondence-supported result (or over a refusal) only with at least
    this depth agreement... Measured on the hard suite's plain pairs (seeds 0–9): the geometric route's right
    results 0.63–0.87 (0.77 or more where the semantic one was wrong), the best-drawing wrong candidates
    0.52–0.70 (the semantic route's half-turns about the floor's normal, a geometric 112° turn)."""
    margin: float = 0.08
    """...and at least this much more than every distinct candidate (the right ones above led by 0.097–0.23)."""
    keep_margin: float = 0.05
    """A result trusted on its own support is refused when a distinct candidate's depth agreement comes within
    this of its own, or exceeds it without the margins above. Correct semantic results on the hard suite led
    the distinct geometric candidates by 0.11–0.28; the geometric route's correct result on hard-plain seed 4
    led the semantic half-turn by 0.06."""
    unrivalled_max_free_space: float = 0.05
    """A candidate with no distinct rival checkable has no lead to show: it wins over a refusal only if, beyond
    the agreement bar, at most this fraction of either map's centres stand in space the other saw empty. Measured
    (2026-12-24, every such winner in the generated suites' runs, with and without the fine stage, and three
    random streams of hard-plain): the 17 correct ones 0.004–0.035 (agreement 0.78–0.90); a disjoint hard pair
    registered coarse only, 0.097 (agreement 0.72); a hard-plain pair registered coarse only, 1.6° off in the
    right pose's basin, 0.027 (still trusted: the fine stage takes it to 0.11°)."""
    half_turn_placements: int = 2
    """When no result is trusted, the best one turned by 180° about each principal axis of the target competes
    too, at this many placements each (`half_turns`; 0: none); one that does not win changes nothing. On the
    hard suite's plain pairs every route's correspondences prefer a half-turn about the floor's normal to the
    truth (seeds 0 and 8): turned back, they draw 0.76 and 0.83 (the results 0.54 and 0.57) and are trusted."""
    half_turn_voxel: float = 0.02
    """Cell of the occupancy grids that place a half-turn, as a fraction of the target's extent."""
    same_shift: float = 0.1
    """Two candidates are one pose when their rotations differ by less than `ransac.distinct_deg` and they put
    the source's centre within this fraction of the target's extent of each other."""


@dataclass
class Candidate:
    label: str
    """'semantic', 'geometric runner-up', ..."""
    route: str
    T_target_source: Sim3
    agreement: float
    """Depth agreement (nan: not checkable)."""
    pixels: int
    thickness: float
    incumbent: bool = False
    """The result the routes' own trust decisions picked."""
    same_as: str | None = None
    """Not checked: one pose with this candidate, which was."""
    free_space: float = math.nan
    """Free-space violations (`verify.free_space_violations`; nan: not measured)."""
    focus: str | None = None
    """The route whose correspondences agreeing with it the depth views looked at (None: its own route's)."""

    def summary(self) -> dict:
        return {"label": self.label, "depth_agreement": self.agreement, "depth_pixels": self.pixels,
                "inlier_thickness": self.thickness, "same_pose_as": self.same_as,
                "viewed_from": self.focus or self.route, "free_space_violations": self.free_space}


@dataclass
class ContestVerdict:
    winner: int
    """Index of the candidate that is the result (the incumbent when the contest changes nothing)."""
    trusted: bool
    reason: str | None
    """None: the incumbent's own verdict stands."""


def same_pose(A: Sim3, B: Sim3, centre: torch.Tensor, target_extent: float, distinct_deg: float,
              cfg: ContestConfig) -> bool:
    """centre: [3] a source point in the overlap (where the two must agree)."""
    shift = float((A.apply(centre[None].double()) - B.apply(centre[None].double())).norm())
    return rotation_error_deg(A.R, B.R) < distinct_deg and shift < cfg.same_shift * target_extent


def valid(c: Candidate, min_thickness: float, min_pixels: int, max_free_space: float = math.inf) -> bool:
    """Whether a candidate competes: its depth agreement was measured on enough pixels of a support that is not
    flat, and its Gaussians do not stand in space the other map saw empty (a transform that does cannot be
    right, however well the depths it draws agree, nor cast doubt on one that does not)."""
    return (math.isfinite(c.agreement) and c.pixels >= min_pixels and c.thickness >= min_thickness
            and not c.free_space > max_free_space)


def decide(cands: list[Candidate], same: list[list[bool]], incumbent_trusted: bool, min_thickness: float,
           min_pixels: int, cfg: ContestConfig, max_free_space: float = math.inf) -> ContestVerdict:
    """same[i][j]: candidates i and j are one pose. Exactly one candidate is the incumbent."""
    inc = next(i for i, c in enumerate(cands) if c.incumbent)
    ok = [i for i, c in enumerate(cands) if valid(c, min_thickness, min_pixels, max_free_space)]
    if not ok:
        return ContestVerdict(inc, incumbent_trusted, None)
    best = max(ok, key=lambda i: cands[i].agreement)
    rivals = [cands[i].agreement for i in ok if not same[best][i]]
    second = max(rivals, default=-math.inf)
    lead = cands[best].agreement - second
    turn = lambda i: rotation_error_deg(cands[i].T_target_source.R, cands[inc].T_target_source.R)  # noqa: E731
    if same[best][inc] and incumbent_trusted:
        if lead >= cfg.keep_margin:
            return ContestVerdict(inc, True, None)
        rival = max((i for i in ok if not same[best][i]), key=lambda i: cands[i].agreement)
        return ContestVerdict(inc, False, (
            f"{cands[rival].label} gives a transform {turn(rival):.0f}° from it whose depths agree nearly as well "
            f"({cands[rival].agreement:.0%} against {cands[best].agreement:.0%}): the scene is symmetric or "
            f"repetitive and the two cannot be told apart"))
    unrivalled_ok = bool(rivals) or cands[best].free_space <= cfg.unrivalled_max_free_space
    if cands[best].agreement >= cfg.min_agreement and lead >= cfg.margin and unrivalled_ok:
        won = cands[best]
        versus = f"the next distinct one's {second:.0%}" if rivals else "no distinct one checkable"
        return ContestVerdict(best, True, (
            f"of {len(cands)} candidates, {won.label}'s transform draws the depths of both maps best "
            f"({won.agreement:.0%} agree, against {versus})"))
    if incumbent_trusted:  # a distinct candidate draws better, but not clearly enough to take its place
        return ContestVerdict(inc, False, (
            f"{cands[best].label} gives a transform {turn(best):.0f}° from it whose depths agree better "
            f"({cands[best].agreement:.0%} against "
            f"{cands[inc].agreement:.0%}), but not clearly enough (at least {cfg.min_agreement:.0%} and a lead of "
            f"{cfg.margin:.0%} needed) to take its place"))
    return ContestVerdict(inc, False, None)


def describe(summary: list[dict]) -> str:
    """One line for the console and report.md from the `support['contest']` record."""
    parts = []
    for c in summary:
        agr = c["depth_agreement"]
        fig = f"{agr:.0%}" if math.isfinite(agr) else (
            f"not checked (one pose with {c['same_pose_as']})" if c.get("same_pose_as") else "not checkable")
        if math.isfinite(agr) and not c["competes"]:
            fig += (f" (out: {c['free_space_violations']:.0%} of its Gaussians in space seen empty)"
                    if c.get("free_space_out") else " (out: its support is flat or too little is drawn)")
        turn = c["rotation_from_result_deg"]
        parts.append(f"{c['label']} {fig}" + (", the result" if turn < 1e-6 else f", {turn:.0f}° from the result"))
    return "candidates' depth agreement: " + "; ".join(parts)
