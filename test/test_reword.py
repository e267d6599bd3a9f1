"""The held-out wording: another grammar for the same programs (training.sim.wording, training.sim.reword)."""
import json

import numpy as np
import pytest

from training.sim.commands import Program
from training.sim.reword import main, reword
from training.sim.wording import (GRAMMARS, GROUP, HELDOUT, PARAPHRASE, TRAIN, TRAINING_GRAMMARS, noun_phrase, typo,
                                  word)


def _phrases(grammar):
    """Every word list of a grammar as one set of strings."""
    out = set()
    for field in ("sides", "ordinals", "ordinals_after", "sizes", "sizes_people", "relations", "templates", "nouns"):
        for values in (getattr(grammar, field) or {}).values():
            out |= set(values)
    return out | set(grammar.far) | set(grammar.clothing) | set(grammar.vehicle_colour or [])


@pytest.mark.parametrize("name", TRAINING_GRAMMARS)
def test_heldout_grammar_shares_no_phrase_with_training(name):
    assert "heldout" not in TRAINING_GRAMMARS
    assert not _phrases(GRAMMARS[name]) & _phrases(HELDOUT)
    assert set(GRAMMARS[name].nouns) == set(HELDOUT.nouns) and set(GRAMMARS[name].templates) == set(HELDOUT.templates)
    assert set(GRAMMARS[name].sides) == set(HELDOUT.sides)


@pytest.mark.parametrize("name", sorted(GRAMMARS))
def test_the_mirror_swaps_every_side_phrase_of_every_grammar(name):
    from training.data.augment import mirror_sides

    sides = GRAMMARS[name].sides
    for left, right in zip(sides["left"], sides["right"]):
        assert mirror_sides(f"park next to the car {left}") == f"park next to the car {right}", left
        assert mirror_sides(f"park next to the car {right}") == f"park next to the car {left}", right
    for phrase in sides["ahead"]:
        assert mirror_sides(f"park next to the car {phrase}") == f"park next to the car {phrase}"


def test_typos_change_letters_but_not_the_side_words():
    rng = np.random.default_rng(0)
    text = "please overtake the white sedan on the left quickly"
    typed = [typo(text, 1.0, rng) for _ in range(20)]
    assert all(t != text and t.split(" ")[-3:-1] == ["the", "left"] for t in typed)
    assert all(len(t.split(" ")) == len(text.split(" ")) for t in typed)  # one edit inside a word, none across
    assert typo(text, 0.0, rng) == text
    assert PARAPHRASE.typo_prob > 0 and TRAIN.typo_prob == HELDOUT.typo_prob == 0  # typos are train-time only


def test_heldout_words_keep_the_program_and_put_the_relation_last():
    rng = np.random.default_rng(0)
    anchor = Program("bus", colour="red")
    program = Program("car", colour="white", side="left", ordinal=2, relation=("behind", anchor))
    for _ in range(50):
        phrase = noun_phrase(program, rng, HELDOUT)
        assert "white" in phrase and "red" in phrase and "second" in phrase
        target, _, anchor_part = phrase.partition(" behind ") if " behind " in phrase else \
            phrase.partition(" following ") if " following " in phrase else phrase.partition(" of the ")
        assert "white" in target and "red" in anchor_part  # the target's colour never moves past the anchor
        assert any(n in target for n in HELDOUT.nouns["car"]) and any(n in anchor_part for n in HELDOUT.nouns["bus"])
    text = word(program, rng, HELDOUT)
    assert text != word(program, np.random.default_rng(0), TRAIN)


def test_the_paraphrase_grammar_puts_a_share_of_its_ordinals_after_the_noun():
    """The held-out grammar's ordinal follows the noun; the paraphrase grammar trains that order with its own
    phrases (half the time), the training grammar never."""
    rng = np.random.default_rng(0)
    program = Program("car", ordinal=2)
    for grammar, low, high in ((PARAPHRASE, 70, 130), (TRAIN, 0, 0), (HELDOUT, 200, 200)):
        phrases = [noun_phrase(program, rng, grammar) for _ in range(200)]
        after = grammar.ordinals_after or grammar.ordinals
        n_after = sum(any(p.endswith(" " + o) for o in after[2]) for p in phrases)
        n_before = sum(p.split(" ")[1] == "second" for p in phrases)
        assert low <= n_after <= high and n_after + n_before == 200, (grammar, n_after, n_before)


def test_reword_cli_keeps_tokens_and_targets(sim_dataroot, tmp_path):
    from training.data.builder import build_dataset

    out = tmp_path / "val_heldout.json"
    assert main(["--dataroot", str(sim_dataroot), "--split", "val", "--out", str(out)]) == 0
    original = json.loads((sim_dataroot / "talk2car" / "val_commands.json").read_text())["commands"]
    reworded = json.loads(out.read_text())["commands"]
    assert [r["command_token"] for r in reworded] == [r["command_token"] for r in original]
    assert all(a["command"] != b["command"] for a, b in zip(original, reworded))
    for a, b in zip(original, reworded):
        assert {k: v for k, v in a.items() if k != "command"} == {k: v for k, v in b.items() if k != "command"}
    dataset = build_dataset({"data": {"dataroot": str(sim_dataroot)}}, "val", commands=str(out))
    assert [c.command for c in dataset.commands] == [r["command"] for r in reworded]
    assert main(["--dataroot", str(tmp_path), "--out", str(tmp_path / "x.json")]) == 2  # not a simulated dataroot
    with pytest.raises(ValueError, match="no program in the sidecar"):
        reword({"commands": [{"command_token": "nope", "command": "x"}]}, {})


def test_parts_split_every_slot_of_a_grammar_once():
    from dataclasses import fields

    from training.sim.wording import PARTS, with_parts

    slots = [slot for part in PARTS.values() for slot in part]
    assert sorted(slots) == sorted(f.name for f in fields(TRAIN))  # each slot in exactly one part
    nouns = with_parts(TRAIN, HELDOUT, ["nouns"])
    assert nouns.nouns == HELDOUT.nouns and nouns.templates == TRAIN.templates and nouns.sides == TRAIN.sides
    frame = with_parts(TRAIN, HELDOUT, ["frame"])
    assert frame.templates == HELDOUT.templates and frame.nouns == TRAIN.nouns and not frame.ordinal_after
    assert with_parts(TRAIN, HELDOUT, list(PARTS)) == HELDOUT
    with pytest.raises(ValueError, match="unknown wording parts"):
        with_parts(TRAIN, HELDOUT, ["verbs"])


def test_reword_parts_change_only_their_words(sim_dataroot, tmp_path):
    out = tmp_path / "nouns.json"
    assert main(["--dataroot", str(sim_dataroot), "--parts", "nouns", "--out", str(out)]) == 0
    programs = json.loads((sim_dataroot / "sim" / "meta.json").read_text())["commands"]
    rows = json.loads(out.read_text())["commands"]
    training_nouns = {n for names in TRAIN.nouns.values() for n in names}
    for row in rows:
        text = row["command"].lower()
        noun = Program.from_dict(programs[row["command_token"]]["program"]).noun
        assert any(n in text for n in HELDOUT.nouns[noun]), text
        assert any(t.split("{np}")[0] in text for t in TRAIN.templates[GROUP[noun]]), text  # the frame stays
    # a training noun inside a held-out one ("vehicle" in "motor vehicle") may appear
    only_training = {n for n in training_nouns if not any(n in h for names in HELDOUT.nouns.values() for h in names)}
    assert not any(f" {n} " in f" {r['command'].lower()} " for r in rows for n in only_training)


def test_train_rewording_words_a_share_of_the_train_commands_again(sim_dataroot, tmp_path):
    """data.train_rewording: about half of the train commands in the paraphrase grammar's words, drawn per command
    (the same draw as the simulator's --train-wording train paraphrase), tokens and targets kept, val untouched; the
    held-out grammar, a bad share and a dataroot without the sidecar are refused."""
    import shutil

    from training.data.builder import build_dataset
    from training.data.talk2car import load_commands
    from training.sim.reword import reword_share

    config = {"data": {"dataroot": str(sim_dataroot), "train_rewording": {"seed": 4}}}
    plain = build_dataset({"data": {"dataroot": str(sim_dataroot)}}, "train").commands
    mixed = build_dataset(config, "train").commands
    assert [c.command_token for c in mixed] == [c.command_token for c in plain]
    changed = [a.command != b.command for a, b in zip(plain, mixed)]
    assert 0.25 < np.mean(changed) < 0.75
    for a, b in zip(plain, mixed):
        assert a.box_token == b.box_token and a.tags == b.tags
    own = {n for names in PARAPHRASE.nouns.values() for n in names} - {n for v in TRAIN.nouns.values() for n in v}
    assert any(any(f" {n}" in c.command.lower() for n in own) for c, ch in zip(mixed, changed) if ch)
    val = build_dataset(config, "val").commands
    assert [c.command for c in val] == [c.command for c in build_dataset({"data": {"dataroot": str(sim_dataroot)}},
                                                                          "val").commands]
    programs = json.loads((sim_dataroot / "sim" / "meta.json").read_text())["commands"]
    commands = load_commands(sim_dataroot / "talk2car" / "train_commands.json")
    assert reword_share(commands, programs, "paraphrase", 0.0) == commands
    assert all(a.command != b.command for a, b in zip(commands, reword_share(commands, programs, "paraphrase", 1.0)))
    with pytest.raises(ValueError, match="evaluation only"):
        reword_share(commands, programs, "heldout", 0.5)
    with pytest.raises(ValueError, match="share"):
        reword_share(commands, programs, "paraphrase", 1.5)
    bare = tmp_path / "bare"
    shutil.copytree(sim_dataroot, bare, ignore=shutil.ignore_patterns("meta.json"))
    with pytest.raises(FileNotFoundError, match="simulated dataroot"):
        build_dataset({"data": {"dataroot": str(bare), "train_rewording": {}}}, "train")
    with pytest.raises(ValueError, match="data.train_rewording"):
        build_dataset({"data": {"dataroot": str(sim_dataroot), "train_rewording": {"fraction": 0.5}}}, "train")


def test_train_rewording_each_epoch_draws_new_words_in_every_epoch(sim_dataroot):
    """each_epoch in data.train_rewording: epoch 0 is the fixed mapping's wording; a later epoch words the commands
    again (the same tokens, targets and tags), the same way whenever that epoch comes (resume replays it); a mapping
    without each_epoch keeps its words in every epoch; a non-bool each_epoch is refused."""
    from training.data.builder import build_dataset

    def train_set(spec):
        return build_dataset({"data": {"dataroot": str(sim_dataroot), "train_rewording": spec}}, "train")

    fixed, fresh = train_set({"seed": 4}), train_set({"seed": 4, "each_epoch": True})
    texts = lambda ds: [c.command for c in ds.commands]  # noqa: E731
    epoch0 = texts(fixed)
    assert texts(fresh) == epoch0
    fresh.set_epoch(1)
    epoch1 = texts(fresh)
    assert 0.2 < np.mean([a != b for a, b in zip(epoch0, epoch1)]) < 0.9
    assert [(c.command_token, c.box_token, c.tags) for c in fresh.commands] == \
        [(c.command_token, c.box_token, c.tags) for c in fixed.commands]
    fresh.set_epoch(2)
    assert texts(fresh) != epoch1
    fresh.set_epoch(0)
    assert texts(fresh) == epoch0
    fresh.set_epoch(1)
    assert texts(fresh) == epoch1
    fixed.set_epoch(3)
    assert texts(fixed) == epoch0
    with pytest.raises(ValueError, match="each_epoch"):
        train_set({"seed": 4, "each_epoch": "yes"})


def test_unknown_names_and_a_list_of_rewordings(sim_dataroot):
    """The unknown-names grammar names every object with an everyday noun that no other grammar uses (the frame and
    modifiers of the training grammar kept); a list in data.train_rewording applies each entry in order, exactly as
    calling reword_share once per entry."""
    from training.data.builder import build_dataset
    from training.data.talk2car import load_commands
    from training.sim.reword import reword_share
    from training.sim.wording import EVERYDAY_NOUNS, UNKNOWN_NAMES

    others = {w for name, g in GRAMMARS.items() if name != "unknown_names"
              for names in g.nouns.values() for n in names for w in n.split()}
    assert not set(EVERYDAY_NOUNS) & others and "unknown_names" in TRAINING_GRAMMARS
    assert set(UNKNOWN_NAMES.nouns) == set(TRAIN.nouns) and UNKNOWN_NAMES.templates == TRAIN.templates
    specs = [{"grammar": "unknown_names", "share": 0.3, "seed": 5}, {"grammar": "paraphrase", "share": 0.5, "seed": 0}]
    mixed = build_dataset({"data": {"dataroot": str(sim_dataroot), "train_rewording": specs}}, "train").commands
    programs = json.loads((sim_dataroot / "sim" / "meta.json").read_text())["commands"]
    expected = load_commands(sim_dataroot / "talk2car" / "train_commands.json")
    for spec in specs:
        expected = reword_share(expected, programs, **spec)
    assert [c.command for c in mixed] == [c.command for c in expected]
    named = [c for c in mixed if any(f" {n}" in c.command.lower() for n in EVERYDAY_NOUNS)]
    assert 0 < len(named) < len(mixed)
    with pytest.raises(ValueError, match="data.train_rewording"):
        build_dataset({"data": {"dataroot": str(sim_dataroot), "train_rewording": [specs[0], "paraphrase"]}}, "train")
