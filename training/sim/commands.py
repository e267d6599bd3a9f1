"""Talk2Car-style commands from structured referring programs, checked by an independent resolver.

A referring expression is a :class:`Program` (noun, colour, side, far, ordinal, size, relation to an
anchor object). :func:`resolve` evaluates a program against the objects of one camera image from
their camera-frame boxes and colours alone, with three-valued predicates: an object that is only
*maybe* on the left (near the boundary), maybe far, maybe behind the anchor... still counts as a
distractor. A program is emitted only when it resolves to exactly one object, definitely.

The generator picks, for a target, an *irreducible* program: one that identifies it and stops doing
so when any one attribute is dropped, so the ``tags`` say what a command *needs* (colour only when
the same class in another colour is in view). It then words it with one of many templates
(``training.sim.wording``).
"""
from __future__ import annotations

import functools
import itertools
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from training.classes import to_super_class
from training.sim.wording import DEFAULT_WORDING, GRAMMARS, word

TAGS = ("class", "color", "side", "ordinal", "relation", "size", "far")
FAR_M = 30.0                        # the ``far`` tag: the referred object is more than 30 m away
MIN_DISTRACTOR_PX = 80.0            # objects showing at least this many pixels are in the resolver's domain
SIDES = ("left", "right", "ahead")
RELATIONS = ("behind", "in_front_of", "next_to", "near")

# noun -> (super classes, fine categories (None: any of those super classes))
NOUNS: dict[str, tuple[frozenset, Optional[frozenset]]] = {
    "car": (frozenset({"car"}), None),
    "vehicle": (frozenset({"car", "truck", "bus", "trailer", "construction_vehicle"}), None),
    "truck": (frozenset({"truck"}), None),
    "bus": (frozenset({"bus"}), None),
    "trailer": (frozenset({"trailer"}), None),
    "construction_vehicle": (frozenset({"construction_vehicle"}), None),
    "motorcycle": (frozenset({"motorcycle"}), None),
    "bicycle": (frozenset({"bicycle"}), None),
    "pedestrian": (frozenset({"pedestrian"}), None),
    "child": (frozenset({"pedestrian"}), frozenset({"human.pedestrian.child"})),
    "worker": (frozenset({"pedestrian"}), frozenset({"human.pedestrian.construction_worker"})),
    "cone": (frozenset({"traffic_cone"}), None),
    "barrier": (frozenset({"barrier"}), None),
}
PRIMARY_NOUN = {"car": "car", "truck": "truck", "bus": "bus", "trailer": "trailer",
                "construction_vehicle": "construction_vehicle", "motorcycle": "motorcycle",
                "bicycle": "bicycle", "pedestrian": "pedestrian", "traffic_cone": "cone", "barrier": "barrier"}


@dataclass(frozen=True)
class Program:
    """A referring expression: which object of an image is meant."""

    noun: str
    colour: Optional[str] = None
    side: Optional[str] = None          # left / right / ahead (camera-frame lateral position)
    far: bool = False                   # more than ~30 m away
    ordinal: Optional[int] = None       # 1 = closest, 2 = second closest, ... among the matches
    size: Optional[str] = None          # big / small among the matches
    relation: Optional[tuple] = None    # (kind, anchor Program)

    def __post_init__(self):
        if self.noun not in NOUNS:
            raise ValueError(f"unknown noun {self.noun!r}")
        if self.side is not None and self.side not in SIDES:
            raise ValueError(f"unknown side {self.side!r}")
        if self.relation is not None and self.relation[0] not in RELATIONS:
            raise ValueError(f"unknown relation {self.relation[0]!r}")

    @property
    def cost(self) -> int:
        """Number of attributes beyond the noun (a relation costs 1 + its anchor's attributes)."""
        own = sum(v is not None and v is not False for v in (self.colour, self.side, self.ordinal, self.size))
        own += int(self.far)
        if self.relation is not None:
            own += 1 + self.relation[1].cost
        return own

    def uses(self) -> set[str]:
        """Tags of the attributes this program (and its anchor) needs."""
        out = {"class"}
        if self.colour:
            out.add("color")
        if self.side:
            out.add("side")
        if self.ordinal:
            out.add("ordinal")
        if self.size:
            out.add("size")
        if self.far:
            out.add("far")
        if self.relation is not None:
            out.add("relation")
            out |= self.relation[1].uses()
        return out

    def to_dict(self) -> dict:
        d = {"noun": self.noun, "colour": self.colour, "side": self.side, "far": self.far,
             "ordinal": self.ordinal, "size": self.size, "relation": None}
        if self.relation is not None:
            d["relation"] = {"kind": self.relation[0], "anchor": self.relation[1].to_dict()}
        return d

    @staticmethod
    def from_dict(d: dict) -> "Program":
        rel = d.get("relation")
        return Program(d["noun"], d.get("colour"), d.get("side"), bool(d.get("far")), d.get("ordinal"),
                       d.get("size"), None if rel is None else (rel["kind"], Program.from_dict(rel["anchor"])))


@dataclass(frozen=True)
class ObjectView:
    """What the resolver knows about an object in one image (camera frame: x right, y down, z forward)."""

    token: str
    category: str
    colour: str
    centre: tuple[float, float, float]
    size: tuple[float, float, float]      # w, l, h
    visible_px: float

    # cached: the program search asks these thousands of times per image (~6,500 super-class lookups per keyframe
    # before the resolver's own cache), always of the same few objects
    @functools.cached_property
    def super_class(self) -> Optional[str]:
        return to_super_class(self.category)

    @functools.cached_property
    def distance(self) -> float:
        return float(np.hypot(self.centre[0], self.centre[2]))

    @functools.cached_property
    def volume(self) -> float:
        return float(np.prod(self.size))


def tags_for(program: Program, target: ObjectView) -> list[str]:
    """The command's tags, in TAGS order: what the program needs, plus ``far`` for targets > 30 m."""
    used = program.uses()
    if target.distance > FAR_M:
        used.add("far")
    return [t for t in TAGS if t in used]


# ------------------------------------------------------------------------------------------------
# The resolver (independent of how programs are generated)
# ------------------------------------------------------------------------------------------------

def _side(o: ObjectView, side: str) -> tuple[bool, bool]:
    """(definitely, possibly) on that side."""
    x = o.centre[0]
    if side == "left":
        return x < -2.0, x < -1.0
    if side == "right":
        return x > 2.0, x > 1.0
    return abs(x) < 1.0, abs(x) < 2.0


def _far(o: ObjectView) -> tuple[bool, bool]:
    return o.distance > 33.0, o.distance > 27.0


def _relation(o: ObjectView, a: ObjectView, kind: str) -> tuple[bool, bool]:
    dx = abs(o.centre[0] - a.centre[0])
    dz = o.centre[2] - a.centre[2]
    if kind == "in_front_of":
        kind, dz = "behind", -dz
    if kind == "behind":
        return (3.0 <= dz <= 18.0 and dx <= 2.0), (1.5 <= dz <= 22.0 and dx <= 3.0)
    if kind == "next_to":
        return (abs(dz) <= 3.0 and 0.8 <= dx <= 4.5), (abs(dz) <= 4.5 and dx <= 6.0)
    dist = float(np.linalg.norm(np.subtract(o.centre, a.centre)))
    return dist <= 6.0, dist <= 8.0


def domain(objects: list[ObjectView]) -> list[ObjectView]:
    """The objects a reader of the image could take into account."""
    return [o for o in objects if o.visible_px >= MIN_DISTRACTOR_PX and o.centre[2] > 0.5]


def resolve(program: Program, objects: list[ObjectView], cache: Optional[dict] = None) -> tuple[list[str], list[str]]:
    """(definite, possible) tokens of the objects ``program`` can mean among ``objects`` (one image).

    A program identifies an object when both lists are that one object. ``cache`` (a dict kept for one
    ``objects`` list, as :func:`make_commands` does) remembers each program's answer: the search asks the same
    programs many times per image (for every target, every anchor and every attribute dropped).
    """
    if cache is None:
        return _resolve(program, objects, None)
    if program not in cache:
        cache[program] = _resolve(program, objects, cache)
    return cache[program]


def _resolve(program: Program, objects: list[ObjectView], cache: Optional[dict]) -> tuple[list[str], list[str]]:
    pool = domain(objects)
    classes, fine = NOUNS[program.noun]
    cand = [o for o in pool if o.super_class in classes and (fine is None or o.category in fine)]
    if program.colour is not None:
        cand = [o for o in cand if o.colour == program.colour]
    sure = {o.token: True for o in cand}
    anchor = None
    if program.relation is not None:
        a_def, a_pos = resolve(program.relation[1], objects, cache)
        if len(a_def) != 1 or a_pos != a_def:
            return [], [o.token for o in cand]       # the anchor itself is ambiguous
        anchor = next(o for o in pool if o.token == a_def[0])
    kept = []
    for o in cand:
        checks = []
        if program.side is not None:
            checks.append(_side(o, program.side))
        if program.far:
            checks.append(_far(o))
        if anchor is not None:
            checks.append((False, False) if o.token == anchor.token else _relation(o, anchor, program.relation[0]))
        if all(p for _, p in checks):
            kept.append(o)
            sure[o.token] = all(d for d, _ in checks)
    if program.ordinal is not None:
        return _pick_ordinal(kept, sure, program.ordinal)
    if program.size is not None:
        return _pick_size(kept, sure, program.size)
    return [o.token for o in kept if sure[o.token]], [o.token for o in kept]


def _pick_ordinal(kept: list[ObjectView], sure: dict, k: int, gap: float = 2.0):
    """The k-th closest (by depth), if the count before it is certain and its neighbours are clearly apart."""
    order = sorted(kept, key=lambda o: o.centre[2])
    if len(order) < k:
        return [], [o.token for o in order]
    pick = order[k - 1]
    ahead = order[:k - 1]
    clear = all(sure[o.token] for o in ahead) and sure[pick.token]
    z = pick.centre[2]
    if k > 1:
        clear &= z - order[k - 2].centre[2] >= gap
    if k < len(order):
        clear &= order[k].centre[2] - z >= gap
    if clear:
        return [pick.token], [pick.token]
    return [], [o.token for o in order]


def _pick_size(kept: list[ObjectView], sure: dict, which: str, margin: float = 1.5):
    """The clearly biggest / smallest of the matches (needs at least two to compare)."""
    if len(kept) < 2:
        return [], [o.token for o in kept]
    order = sorted(kept, key=lambda o: o.volume, reverse=(which == "big"))
    a, b = order[0].volume, order[1].volume
    clear = (a >= margin * b) if which == "big" else (b >= margin * a)
    if clear and sure[order[0].token]:
        return [order[0].token], [order[0].token]
    return [], [o.token for o in order]


def identifies(program: Program, target: ObjectView, objects: list[ObjectView], cache: Optional[dict] = None) -> bool:
    definite, possible = resolve(program, objects, cache)
    return definite == [target.token] and possible == [target.token]


# ------------------------------------------------------------------------------------------------
# Program search: irreducible programs that identify the target
# ------------------------------------------------------------------------------------------------

# Weights when choosing among a target's irreducible programs (per attribute used, times
# _COST_DECAY per attribute). Tuned so that a default run has ~1/3 colour commands (real Talk2Car
# val: 30 %) and side / ordinal / relation each in ~20-30 % of the commands.
_PREFERENCE = {"colour": 0.35, "side": 3.0, "ordinal": 0.3, "far": 0.6, "size": 1.0, "relation": 1.5}
_COST_DECAY = 0.5   # each extra attribute halves a program's chance


def _nouns_for(target: ObjectView, rng: np.random.Generator) -> list[str]:
    primary = PRIMARY_NOUN[target.super_class]
    nouns = [primary]
    if target.super_class in ("car", "truck", "bus") and rng.random() < 0.25:
        nouns.append("vehicle")
    if target.category == "human.pedestrian.child" and rng.random() < 0.5:
        nouns.append("child")
    if target.category == "human.pedestrian.construction_worker" and rng.random() < 0.6:
        nouns.append("worker")
    return nouns


def _simple_programs(target: ObjectView, rng, max_cost: int):
    """Candidate programs without relation, cheapest first per noun (not yet checked)."""
    side = next((s for s in SIDES if _side(target, s)[0]), None)
    options = {"colour": {"colour": target.colour}}
    if side is not None:
        options["side"] = {"side": side}
    if _far(target)[0]:
        options["far"] = {"far": True}
    for noun in _nouns_for(target, rng):
        for cost in range(0, max_cost + 1):
            for combo in itertools.combinations(sorted(options), cost):
                yield Program(noun, **{k: v for key in combo for k, v in options[key].items()}), combo
            if cost >= 1:  # ordinal / size on top of cost - 1 filters
                for combo in itertools.combinations(sorted(options), cost - 1):
                    base = {k: v for key in combo for k, v in options[key].items()}
                    for k in (1, 2, 3) if combo else (1,):  # "the second car" needs a side or colour
                        yield Program(noun, **base, ordinal=k), combo + ("ordinal",)
                    for size in ("big", "small"):
                        yield Program(noun, **base, size=size), combo + ("size",)


def _relation_programs(target: ObjectView, objects: list[ObjectView], rng, max_anchor_cost: int,
                       cache: Optional[dict] = None):
    """Programs relating the target to a uniquely describable anchor next to it."""
    for anchor in domain(objects):
        if anchor.token == target.token:
            continue
        kinds = [kind for kind in RELATIONS if _relation(target, anchor, kind)[0]]
        if not kinds:
            continue
        anchor_prog = find_program(anchor, objects, rng, max_cost=max_anchor_cost, allow_relation=False, cache=cache)
        if anchor_prog is None:
            continue
        for kind in kinds:
            for noun in _nouns_for(target, rng):
                yield Program(noun, relation=(kind, anchor_prog)), ("relation",)
                yield Program(noun, colour=target.colour, relation=(kind, anchor_prog)), ("colour", "relation")


def _without(p: Program, key: str) -> Program:
    """The program with one attribute dropped."""
    if key == "relation":
        return Program(p.noun, p.colour, p.side, p.far, p.ordinal, p.size, None)
    return Program(p.noun, **{**{k: getattr(p, k) for k in ("colour", "side", "far", "ordinal", "size")},
                              key: False if key == "far" else None}, relation=p.relation)


def _attributes(p: Program) -> list[str]:
    return [k for k in ("colour", "side", "far", "ordinal", "size", "relation") if getattr(p, k)]


def find_program(target: ObjectView, objects: list[ObjectView], rng: np.random.Generator,
                 max_cost: int = 3, allow_relation: bool = True, cache: Optional[dict] = None) -> Optional[Program]:
    """An irreducible program that identifies ``target``: it does, and dropping any one of its
    attributes makes it fail. Chosen at random, shorter ones and colour / side / relation favoured.
    ``cache``: :func:`resolve`'s, for this ``objects`` list.
    """
    found: dict[Program, tuple] = {}
    for prog, combo in _simple_programs(target, rng, max_cost):
        if prog not in found and identifies(prog, target, objects, cache):
            found[prog] = combo
    if allow_relation:
        best = min((p.cost for p in found), default=None)
        # Relations only when nothing simpler than the relation itself would do.
        if best is None or best >= 1:
            for prog, combo in _relation_programs(target, objects, rng, max_anchor_cost=1, cache=cache):
                if prog.cost <= max_cost and prog not in found and identifies(prog, target, objects, cache):
                    found[prog] = combo
    irreducible = [(p, combo) for p, combo in found.items()
                   if not any(identifies(_without(p, k), target, objects, cache) for k in _attributes(p))]
    if not irreducible:
        return None
    weights = np.array([_COST_DECAY ** p.cost * np.prod([_PREFERENCE[k] for k in combo]) for p, combo in irreducible])
    return irreducible[int(rng.choice(len(irreducible), p=weights / weights.sum()))][0]


@dataclass
class Command:
    target: ObjectView
    program: Program
    text: str
    tags: list[str] = field(default_factory=list)
    grammar: str = "train"   # the wording's grammar (training.sim.wording.GRAMMARS)


# How often each class is the referred object in real Talk2Car (relative weights).
TARGET_WEIGHT = {"car": 1.0, "pedestrian": 1.1, "truck": 1.4, "bus": 1.5, "motorcycle": 1.4, "bicycle": 1.3,
                 "barrier": 1.0, "traffic_cone": 1.0, "trailer": 1.2, "construction_vehicle": 1.5}


def make_commands(referable: list[ObjectView], objects: list[ObjectView], n: int,
                  rng: np.random.Generator, taken: Optional[set] = None, wordings: int = 2,
                  grammars: tuple = DEFAULT_WORDING) -> list[Command]:
    """Up to ``n`` commands about the referable objects of one image, each unique in wording.

    Distinct targets first; when there are fewer targets than ``n``, further commands re-word a
    target with another of its minimal programs, up to ``wordings`` commands per target. Each command is worded
    by one of ``grammars`` (names in :data:`~training.sim.wording.GRAMMARS`), drawn uniformly when several.
    """
    taken = set() if taken is None else taken
    if not referable:
        return []
    w = np.array([TARGET_WEIGHT.get(o.super_class, 1.0) for o in referable])
    order = [int(i) for i in rng.choice(len(referable), size=len(referable), replace=False, p=w / w.sum())]
    programs = {}
    out = []
    cache: dict = {}  # resolve()'s answers for this image's objects
    for i in itertools.chain(*[order] * int(wordings)):
        if len(out) >= n:
            break
        target = referable[i]
        if i not in programs or programs[i] is not None:  # a second command of a target: maybe another program
            programs[i] = find_program(target, objects, rng, cache=cache)
        if programs[i] is None:
            continue
        grammar = grammars[int(rng.integers(len(grammars)))] if len(grammars) > 1 else grammars[0]
        for _ in range(10):
            text = word(programs[i], rng, GRAMMARS[grammar])
            if text not in taken:
                taken.add(text)
                out.append(Command(target, programs[i], text, tags_for(programs[i], target), grammar))
                break
    return out
