"""Wording of referring programs: the training grammar and a held-out one that training never uses.

A :class:`Grammar` is everything that turns a :class:`~training.sim.commands.Program` into words: nouns,
modifier phrases, where the colour goes, action templates and filler. ``TRAIN`` words every command the simulator
writes. ``HELDOUT`` says the same programs with other templates, other synonyms and another word order (colour
and ordinal after the noun, modifiers in random order): ``python -m training.sim.reword`` re-words a split with
it, so AP on it against AP on the original wording measures how grounding holds when the words change and the
targets do not (issue 14's held-out wording bar). ``PARAPHRASE`` is a second training grammar with its own words
(and typos), for train-time wording diversity; ``UNKNOWN_NAMES`` the training grammar with names that tell nothing.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Optional

import numpy as np

NOUN_WORDS = {
    "car": ["car", "car", "car", "sedan", "auto", "hatchback"],
    "vehicle": ["vehicle"],
    "truck": ["truck", "truck", "lorry", "delivery truck", "van"],
    "bus": ["bus", "bus", "city bus", "coach"],
    "trailer": ["trailer", "semi trailer", "cargo trailer"],
    "construction_vehicle": ["construction vehicle", "excavator", "digger", "construction machine"],
    "motorcycle": ["motorcycle", "motorbike", "scooter", "motorcycle"],
    "bicycle": ["bicycle", "bike", "bicycle", "push bike"],
    "pedestrian": ["pedestrian", "person", "guy", "man", "woman", "lady", "pedestrian"],
    "child": ["child", "kid", "little kid"],
    "worker": ["construction worker", "worker", "road worker"],
    "cone": ["cone", "traffic cone", "pylon"],
    "barrier": ["barrier", "roadblock", "barricade"],
}
PEOPLE = {"pedestrian", "child", "worker"}
SIDE_WORDS = {
    "left": ["on the left", "on the left side", "to the left", "on your left", "on our left",
             "on the left-hand side", "at the left"],
    "right": ["on the right", "on the right side", "to the right", "on your right", "on our right",
              "on the right-hand side", "at the right"],
    "ahead": ["in front of us", "ahead of us", "right in front of us", "straight ahead", "just ahead"],
}
FAR_WORDS = ["far ahead", "in the distance", "far away", "way up ahead", "further down the road"]
ORDINAL_WORDS = {1: ["closest", "nearest", "first"], 2: ["second", "second closest"], 3: ["third"]}
SIZE_WORDS = {"big": ["big", "large", "bigger", "huge"], "small": ["small", "little", "smaller", "tiny"]}
SIZE_WORDS_PEOPLE = {"big": ["tall", "taller", "big"], "small": ["little", "short", "small"]}
RELATION_WORDS = {
    "behind": ["behind {a}", "just behind {a}", "right behind {a}", "after {a}"],
    "in_front_of": ["in front of {a}", "just in front of {a}", "between us and {a}", "before {a}"],
    "next_to": ["next to {a}", "beside {a}", "alongside {a}", "right next to {a}"],
    "near": ["near {a}", "close to {a}", "by {a}", "near to {a}"],
}
CLOTHING = ["in {c}", "in the {c} shirt", "wearing {c}", "in the {c} jacket", "dressed in {c}", "with the {c} top"]

TEMPLATES = {
    "vehicle": [
        "park behind {np}", "pull up behind {np}", "park next to {np}", "stop next to {np}", "follow {np}",
        "keep following {np}", "overtake {np}", "pass {np}", "let {np} pass", "let {np} go first",
        "stay behind {np}", "switch lanes and get behind {np}", "drop me off next to {np}", "stop right behind {np}",
        "yield to {np}", "watch out for {np}", "turn after {np} has passed", "pull over near {np}",
        "go around {np}", "keep a safe distance from {np}", "my friend is in {np}, pull up next to it",
        "park in the spot after {np}", "honk at {np}", "slow down, {np} is braking", "get closer to {np}",
        "don't hit {np}", "pull in front of {np}", "wait until {np} has moved", "stop behind {np} and wait",
        "that is my uncle in {np}. stop next to it", "drive past {np} slowly", "change lanes to avoid {np}",
    ],
    "person": [
        "pick up {np}", "stop next to {np}", "pull over next to {np}", "wait for {np} to cross",
        "let {np} cross first", "watch out for {np}", "slow down for {np}", "drop me off near {np}",
        "follow {np}", "give {np} a ride", "stop, {np} wants to cross", "{np} is my friend, pick them up",
        "honk at {np}", "park near {np}", "be careful, {np} is close to the road", "stop so {np} can get in",
        "wave at {np}", "let {np} get in the car", "drive slowly past {np}", "pull up beside {np}",
    ],
    "cycle": [
        "pass {np} carefully", "let {np} go first", "follow {np}", "watch out for {np}", "slow down for {np}",
        "keep your distance from {np}", "overtake {np} when it is safe", "stop behind {np}", "park next to {np}",
        "give {np} some room", "don't hit {np}", "stay behind {np}", "wait for {np} to pass",
    ],
    "static": [
        "avoid {np}", "drive around {np}", "go around {np}", "park next to {np}", "stop before {np}",
        "don't hit {np}", "pull over after {np}", "stop in front of {np}", "steer clear of {np}",
        "park right behind {np}", "slow down near {np}", "mind {np}", "stop next to {np}",
    ],
}
GROUP = {"car": "vehicle", "vehicle": "vehicle", "truck": "vehicle", "bus": "vehicle", "trailer": "vehicle",
         "construction_vehicle": "vehicle", "pedestrian": "person", "child": "person", "worker": "person",
         "motorcycle": "cycle", "bicycle": "cycle", "cone": "static", "barrier": "static"}
# Openers that need an imperative ("can you" + "park behind ..."), and those that go with any sentence.
REQUEST_PREFIXES = ["can you ", "could you please ", "i want you to ", "please ", "could you "]
PREFIXES = ["", "", "", "", "", "hey, ", "okay, ", "now ", "alright, ", "ok ", "so, "]
SUFFIXES = ["", "", "", ".", ".", " please.", " when it is safe.", " so i can get out.", " and wait for me.",
            " i need to grab something.", " we are in a hurry.", " thanks!", " right now."]


NOT_IMPERATIVE = ("{", "my ", "that ", "be ", "stop,", "slow down,")


@dataclass(frozen=True)
class Grammar:
    nouns: dict
    sides: dict
    far: list
    ordinals: dict
    sizes: dict
    sizes_people: dict
    relations: dict
    clothing: list
    templates: dict
    request_prefixes: list
    prefixes: list
    suffixes: list
    vehicle_colour: Optional[list] = None   # None: the colour word before the noun; else phrases after it
    ordinal_after: float = 0.0              # share of ordinals after the noun: "the car that is second closest"
    ordinals_after: Optional[dict] = None   # their phrases, when they differ from ``ordinals`` (which come before)
    shuffle_after: bool = False             # the modifiers after the noun (but the relation) in random order
    not_imperative: tuple = NOT_IMPERATIVE  # template starts that rule out "can you" in front
    typo_prob: float = 0.0                  # per word: one letter swapped, dropped or doubled (see :func:`typo`)

    def imperative(self, template: str) -> bool:
        """Templates that start with a verb ("park behind {np}") can take "can you" in front."""
        return not template.startswith(self.not_imperative) and "," not in template


TRAIN = Grammar(NOUN_WORDS, SIDE_WORDS, FAR_WORDS, ORDINAL_WORDS, SIZE_WORDS, SIZE_WORDS_PEOPLE, RELATION_WORDS,
                CLOTHING, TEMPLATES, REQUEST_PREFIXES, PREFIXES, SUFFIXES)

HELDOUT = Grammar(
    nouns={
        "car": ["automobile", "passenger car", "saloon", "family car", "compact car"],
        "vehicle": ["motor vehicle", "road vehicle"],
        "truck": ["pickup truck", "box truck", "goods vehicle", "pickup"],
        "bus": ["transit bus", "shuttle bus", "public bus", "double decker"],
        "trailer": ["flatbed trailer", "tow trailer", "flatbed"],
        "construction_vehicle": ["bulldozer", "backhoe", "work vehicle", "road roller"],
        "motorcycle": ["moped", "dirt bike", "motor cycle"],
        "bicycle": ["cycle", "pushbike", "road bike"],
        "pedestrian": ["walker", "passerby", "individual", "person on foot"],
        "child": ["toddler", "youngster", "young child"],
        "worker": ["workman", "builder", "man at work"],
        "cone": ["safety cone", "road cone", "marker cone"],
        "barrier": ["fence", "crash barrier", "road barrier", "jersey barrier"],
    },
    sides={
        "left": ["over on the left", "to our left", "left of us", "on the lefthand side", "off to the left",
                 "on the left of the road"],
        "right": ["over on the right", "to our right", "right of us", "on the righthand side", "off to the right",
                  "on the right of the road"],
        "ahead": ["directly ahead", "dead ahead", "up ahead of us", "in our lane"],
    },
    far=["a long way off", "way out in the distance", "far down the street", "quite far from us", "at a distance"],
    ordinals={1: ["closest to us", "that is nearest", "nearest to our car"],
              2: ["that is second closest", "second nearest to us"],
              3: ["that is third closest", "third nearest to us"]},
    sizes={"big": ["massive", "giant", "bulky", "biggest"], "small": ["smallest", "teeny", "miniature"]},
    sizes_people={"big": ["tallest", "towering"], "small": ["shortest", "smallest", "petite"]},
    relations={
        "behind": ["parked behind {a}", "at the back of {a}", "that is behind {a}", "following {a}"],
        "in_front_of": ["ahead of {a}", "that is in front of {a}", "just ahead of {a}", "leading {a}"],
        "next_to": ["at the side of {a}", "adjacent to {a}", "that is next to {a}", "side by side with {a}"],
        "near": ["in the vicinity of {a}", "not far from {a}", "close by {a}", "around {a}"],
    },
    clothing=["who wears {c}", "with a {c} coat", "in {c} clothes", "wearing a {c} sweater", "whose shirt is {c}"],
    templates={
        "vehicle": [
            "head towards {np}", "take me up to {np}", "see {np}? get behind it", "there is {np}, stop beside it",
            "i'd like to park beside {np}", "move in behind {np}", "tail {np}", "trail {np} for a while",
            "keep clear of {np}", "bring us alongside {np}", "get in line behind {np}", "go and park near {np}",
            "{np} is our target, follow it", "steer towards {np}", "my wife is waiting in {np}, go there",
            "approach {np} slowly", "wait behind {np}", "head for {np} and stop there",
        ],
        "person": [
            "collect {np}", "pick {np} up", "{np} needs a lift, stop there", "stop for {np}",
            "approach {np} and stop", "make room for {np}", "give way to {np}", "head over to {np}", "meet {np}",
            "take {np} home", "we are picking up {np}", "brake for {np}",
        ],
        "cycle": [
            "give way to {np}", "trail {np}", "keep back from {np}", "make room for {np}", "brake for {np}",
            "drive behind {np}", "head towards {np}", "leave space for {np}",
        ],
        "static": [
            "keep clear of {np}", "swerve around {np}", "halt before {np}", "park close to {np}",
            "stay away from {np}", "pull up by {np}", "head towards {np}", "go past {np}",
        ],
    },
    request_prefixes=["would you ", "kindly ", "i'd like you to ", "can we "],
    prefixes=["", "", "", "", "listen, ", "right, ", "so ", "um, ", "well, "],
    suffixes=["", "", ".", "!", " if you can.", " thank you.", " quickly.", " as soon as possible.", " for me."],
    vehicle_colour=["that is {c}", "painted {c}", "coloured {c}", "which is {c}", "with {c} paint"],
    ordinal_after=1.0,
    shuffle_after=True,
    not_imperative=NOT_IMPERATIVE + ("i'd ", "we ", "see ", "there "),
)
# A second training grammar (issue 14's train-time wording diversity): its own synonyms and templates, a vehicle's
# colour after the noun, half its ordinals after it ("second in line"), modifiers in random order, and typos. It
# shares no phrase with HELDOUT (tested), so the held-out wording stays unseen; mixed with TRAIN by ``python -m
# training.sim --train-wording train paraphrase``.
PARAPHRASE = Grammar(
    nouns={
        "car": ["car", "sedan", "station wagon", "coupe", "suv", "estate car"],
        "vehicle": ["vehicle", "motorcar"],
        "truck": ["truck", "panel van", "cargo truck", "utility truck"],
        "bus": ["bus", "minibus", "omnibus", "tour bus"],
        "trailer": ["trailer", "towed trailer", "box trailer"],
        "construction_vehicle": ["construction vehicle", "loader", "crane truck", "earth mover"],
        "motorcycle": ["motorcycle", "motor bike", "two-wheeler", "vespa"],
        "bicycle": ["bicycle", "bicycle rider", "cyclist", "mountain bike"],
        "pedestrian": ["pedestrian", "person walking", "gentleman", "girl", "boy", "someone"],
        "child": ["child", "kiddo", "young kid", "schoolkid"],
        "worker": ["worker", "workman in a vest", "construction guy", "road crew member"],
        "cone": ["cone", "street cone", "traffic pylon", "witch hat"],
        "barrier": ["barrier", "roadblock barrier", "concrete barrier", "blockade"],
    },
    sides={
        "left": ["on the left", "towards the left", "on the left side", "on the left side of the street",
                 "to your left"],
        "right": ["on the right", "towards the right", "on the right side", "on the right side of the street",
                  "to your right"],
        "ahead": ["before us", "in front", "ahead", "straight in front of us"],
    },
    far=["quite far ahead", "far off", "some distance away", "far in front", "down the road"],
    ordinals={1: ["closest", "nearest", "first"], 2: ["second", "second nearest"], 3: ["third", "third nearest"]},
    ordinal_after=0.5,
    ordinals_after={1: ["nearest us", "which is the closest", "that comes first"],
                    2: ["second in line", "which is second nearest", "that comes second"],
                    3: ["third in line", "which is third nearest", "that comes third"]},
    sizes={"big": ["big", "large", "enormous", "oversized"], "small": ["small", "little", "compact", "mini"]},
    sizes_people={"big": ["tall", "big", "grown"], "small": ["little", "short", "small"]},
    relations={
        "behind": ["behind {a}", "back of {a}", "directly behind {a}", "in back of {a}"],
        "in_front_of": ["in front of {a}", "ahead of {a} a bit", "in front of where {a} is", "up front of {a}"],
        "next_to": ["next to {a}", "beside {a}", "by the side of {a}", "right beside {a}"],
        "near": ["near {a}", "nearby {a}", "close to {a}", "a bit near {a}"],
    },
    clothing=["in {c}", "in a {c} shirt", "in a {c} coat", "with {c} clothing", "who is dressed in {c}"],
    templates={
        "vehicle": [
            "park behind {np}", "go behind {np}", "stop beside {np}", "pull in beside {np}", "follow {np}",
            "stick with {np}", "drive by {np}", "let {np} through", "get behind {np} and stop",
            "drive up to {np}", "find a spot next to {np}", "keep away from {np}", "pull alongside {np}",
            "we need to follow {np}", "my brother is in {np}, stop by it", "move closer to {np}",
            "do not bump into {np}", "line up behind {np}", "slow down behind {np}", "stop near {np}",
        ],
        "person": [
            "pick up {np}", "stop beside {np}", "pull up for {np}", "wait so {np} can cross", "let {np} walk by",
            "drop me off by {np}", "go slow near {np}", "give {np} a lift", "stop and let {np} in",
            "that is {np}, pick them up", "drive up to {np}", "look out for {np}", "stop by {np}",
        ],
        "cycle": [
            "pass by {np} slowly", "let {np} go ahead", "follow {np}", "look out for {np}", "go slow behind {np}",
            "keep back behind {np}", "pass {np} when you can", "stop behind {np}", "park beside {np}",
        ],
        "static": [
            "go around {np}", "avoid hitting {np}", "park beside {np}", "stop short of {np}",
            "drive by {np}", "do not hit {np}", "stop near {np}", "keep away from {np}",
        ],
    },
    request_prefixes=["can you ", "please ", "could you ", "would you please ", "go ahead and "],
    prefixes=["", "", "", "", "hey ", "ok, ", "driver, ", "excuse me, ", "hmm, "],
    suffixes=["", "", ".", ".", " please", " now.", " thanks.", " when you can.", " ok?", " alright?"],
    vehicle_colour=["in {c}", "of a {c} colour", "with a {c} body", "{c} in colour", "whose paint is {c}"],
    shuffle_after=True,
    not_imperative=NOT_IMPERATIVE + ("we ", "do not "),
    typo_prob=0.02,
)
# Everyday nouns that no grammar uses as a name. ``UNKNOWN_NAMES`` is the training grammar with every object (and
# anchor) named by one of them: commands whose name tells nothing, meant to teach a model to fall back on the other
# words (colour, side, distance) when a name is new. Measured, it does not hold: +1.9 on the dev words at the main
# job's schedule, -1.9 on the long one, where unseen names for people fall ("Unknown names in training",
# docs/EXPERIMENTS.md); no config uses it.
EVERYDAY_NOUNS = ["teapot", "violin", "pillow", "lantern", "cabbage", "kettle", "saxophone", "umbrella", "pumpkin",
                  "candle", "sofa", "harp", "blanket", "cactus", "ladle", "mirror", "trumpet", "basket", "wardrobe",
                  "pineapple", "doorknob", "carpet", "banjo", "feather", "spoon", "compass", "hammock", "bucket",
                  "cushion", "walnut", "thimble", "curtain", "accordion", "onion", "teacup", "chandelier", "broom",
                  "notebook", "tuba", "pebble"]
UNKNOWN_NAMES = replace(TRAIN, nouns={noun: EVERYDAY_NOUNS for noun in TRAIN.nouns})
GRAMMARS = {"train": TRAIN, "paraphrase": PARAPHRASE, "heldout": HELDOUT, "unknown_names": UNKNOWN_NAMES}
# The slots of a grammar in three parts, to see which part of a new wording costs accuracy (``reword --parts``):
# the object's name, the phrases that pick it out among others, and the sentence around the noun phrase.
PARTS = {
    "nouns": ("nouns",),
    "modifiers": ("sides", "far", "ordinals", "sizes", "sizes_people", "relations", "clothing", "vehicle_colour",
                  "ordinal_after", "ordinals_after", "shuffle_after"),
    "frame": ("templates", "request_prefixes", "prefixes", "suffixes", "not_imperative", "typo_prob"),
}
TRAINING_GRAMMARS = ("train", "paraphrase", "unknown_names")   # HELDOUT is for evaluation only
DEFAULT_WORDING = ("train",)                  # the simulator's wording unless told otherwise (val's always)


def with_parts(base: Grammar, other: Grammar, parts) -> Grammar:
    """``base`` with the slots of ``parts`` (names in :data:`PARTS`) taken from ``other``."""
    unknown = [p for p in parts if p not in PARTS]
    if unknown:
        raise ValueError(f"unknown wording parts {unknown}; known: {list(PARTS)}")
    return replace(base, **{slot: getattr(other, slot) for part in parts for slot in PARTS[part]})


def noun_phrase(p, rng: np.random.Generator, grammar: Grammar = TRAIN, determiner: Optional[str] = None) -> str:
    pick = lambda xs: xs[int(rng.integers(len(xs)))]  # noqa: E731
    noun = pick(grammar.nouns[p.noun])
    pre, post = [], []
    if p.ordinal is not None:
        # a draw only for a share strictly between 0 and 1: TRAIN and HELDOUT keep their random streams (and words)
        after = grammar.ordinal_after >= 1 or (grammar.ordinal_after > 0 and rng.random() < grammar.ordinal_after)
        phrases = (grammar.ordinals_after or grammar.ordinals) if after else grammar.ordinals
        (post if after else pre).append(pick(phrases[p.ordinal]))
    if p.size is not None:
        pre.append(pick(grammar.sizes_people[p.size] if p.noun in PEOPLE else grammar.sizes[p.size]))
    if p.colour is not None:
        if p.noun in PEOPLE:
            post.append(pick(grammar.clothing).format(c=p.colour))
        elif grammar.vehicle_colour is None:
            pre.append(p.colour)
        else:
            post.append(pick(grammar.vehicle_colour).format(c=p.colour))
    if p.side is not None:
        post.append(pick(grammar.sides[p.side]))
    if p.far:
        post.append(pick(grammar.far))
    if grammar.shuffle_after and len(post) > 1:
        post = [post[int(i)] for i in rng.permutation(len(post))]
    if p.relation is not None:  # last, so that no modifier of the target reads as one of the anchor
        kind, anchor = p.relation
        post.append(pick(grammar.relations[kind]).format(a=noun_phrase(anchor, rng, grammar, "the")))
    if determiner is None:
        determiner = "the" if (pre or post or rng.random() < 0.6) else pick(["that", "this", "the"])
    return " ".join([determiner, *pre, noun, *post])


SIDE_LETTERS = ("left", "right")   # typos spare the side words: the left/right mirror must still find them


def typo(text: str, prob: float, rng: np.random.Generator) -> str:
    """Each word of 4+ letters (but the side words) gets, with probability ``prob``, one letter swapped with the
    next, dropped or doubled: how people type into a phone, and what WordPiece then splits differently."""
    words = text.split(" ")
    hit = rng.random(len(words)) < prob
    for i in np.flatnonzero(hit):
        w = words[int(i)]
        if len(w) < 4 or not w.isalpha() or any(s in w.lower() for s in SIDE_LETTERS):
            continue
        j, kind = int(rng.integers(1, len(w) - 1)), int(rng.integers(3))
        words[int(i)] = (w[:j] + w[j + 1] + w[j] + w[j + 2:] if kind == 0 else
                         w[:j] + w[j + 1:] if kind == 1 else w[:j] + w[j] + w[j:])
    return " ".join(words)


def word(program, rng: np.random.Generator, grammar: Grammar = TRAIN) -> str:
    """A Talk2Car-like command for the program: an action template, a noun phrase, some filler."""
    pick = lambda xs: xs[int(rng.integers(len(xs)))]  # noqa: E731
    template = pick(grammar.templates[GROUP[program.noun]])
    prefix = pick(grammar.request_prefixes) if grammar.imperative(template) and rng.random() < 0.3 else \
        pick(grammar.prefixes)
    suffix = pick(grammar.suffixes)
    if "please" in prefix:
        suffix = suffix.replace(" please.", ".")
    text = prefix + template.format(np=noun_phrase(program, rng, grammar)) + suffix
    if grammar.typo_prob:
        text = typo(text, grammar.typo_prob, rng)
    if rng.random() < 0.25:
        text = text[0].upper() + text[1:]
    return text
