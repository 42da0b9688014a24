"""The offline labeller's contents rule: a container named after what it holds ("wine bottle") is also
labelled with its contents and their WordNet classes; other objects get nothing from it."""

from __future__ import annotations

import pytest

from saaf.labels.offline import OfflineLabeller
from saaf.scene.scene import Instance
from saaf.scene.synth import CATALOGUE


@pytest.fixture(scope="module")
def labeller() -> OfflineLabeller:
    return OfflineLabeller()


def _inst(name: str, **change) -> Instance:
    spec = CATALOGUE[name]
    row = dict(
        id=1,
        label=spec.label,
        category=spec.category,
        supercategories=list(spec.supercategories),
        color=spec.color,
        description=spec.description,
    )
    return Instance(**(row | change))


def _levels(labeller: OfflineLabeller, inst: Instance) -> dict[str, str]:
    return {lab.text: lab.level for lab in labeller.labels_for(inst, ["tall", "upright"])}


def test_wine_bottle_gets_its_contents_and_their_drink_classes(labeller):
    wine = _levels(labeller, _inst("wine_bottle"))
    for text in ("wine", "a bottle of wine", "the bottle of wine"):
        assert wine[text] == "category", text  # a kind look-alikes may share, not "this very object"
    for text in ("alcohol", "alcoholic beverage", "beverage", "drink"):
        assert wine[text] == "supercategory", text
    # The name stays the first specific label; WordNet's adjective-like synonyms are left out.
    assert labeller.labels_for(_inst("wine_bottle"), [])[0].text == "wine bottle"
    assert "potable" not in wine and "drinkable" not in wine and "intoxicant" not in wine


def test_two_bottles_of_different_drinks_share_the_class_not_the_contents(labeller):
    wine = set(_levels(labeller, _inst("wine_bottle")))
    beer = set(_levels(labeller, _inst("beer_bottle")))
    water = set(_levels(labeller, _inst("water_bottle")))
    assert {"drink", "beverage", "alcoholic beverage"} <= wine & beer
    assert "wine" in wine - beer and "beer" in beer - wine and "a bottle of beer" not in wine
    assert "a bottle of water" in water and not {"wine", "beer"} & water
    # The soda cans hold one drink: they share it, as look-alikes do.
    red, blue = set(_levels(labeller, _inst("red_can"))), set(_levels(labeller, _inst("blue_can")))
    assert {"soda", "a can of soda", "soft drink"} <= red & blue
    # ... but no specific-level label: tracks that share one are fragments of one object to the label stage.
    specific = [
        {lab.text for lab in labeller.labels_for(_inst(n), []) if lab.level == "specific"}
        for n in ("red_can", "blue_can")
    ]
    assert not specific[0] & specific[1]


@pytest.mark.parametrize("name", ["red_apple", "soccer_ball", "lemon", "red_mug", "white_bowl", "red_book"])
def test_objects_that_name_no_contents_get_nothing_from_the_rule(labeller, name):
    """Not containers (apple, ball, lemon, book), or containers only a colour qualifies (mug, bowl):
    the labels are those of ``contents=False`` exactly."""
    inst = _inst(name)
    assert labeller.contents_of(inst, [inst.category]) is None
    off = OfflineLabeller(contents=False)
    assert labeller.labels_for(inst, ["round"]) == off.labels_for(inst, ["round"])


def test_contents_off_gives_the_labels_without_the_rule(labeller):
    off = _levels(OfflineLabeller(contents=False), _inst("wine_bottle"))
    assert "wine" not in off and "drink" not in off and "wine bottle" in off
    assert set(off) < set(_levels(labeller, _inst("wine_bottle")))


def test_contents_from_a_description_and_colour_words_are_no_contents(labeller):
    # A scene from another tool: the name is only the category, the description says what it holds.
    carton = _inst("milk", label="carton", description="a carton of orange juice with a straw")
    text, sense = labeller.contents_of(carton, ["carton"])
    assert text == "orange juice" and sense.name() == "orange_juice.n.01"
    assert "a carton of orange juice" in _levels(labeller, carton)
    # "green" is a colour before it is greens: a green can names no contents, colour field or not.
    can = _inst("green_can", label="green can", color="", description="a green aluminium can")
    assert labeller.contents_of(can, ["can", "tin"]) is None
    lex = labeller.lex
    assert lex.food_sense("green") is None and lex.food_sense("white") is None
    assert lex.food_sense("cereal").name() == "cereal.n.03"  # the sense "cereal" heads
    assert lex.is_container(["bottle"], ["container"]) and not lex.is_container(["apple"], ["fruit"])


def test_the_rule_is_in_the_label_stage_digest():
    from saaf.labels import LabelsConfig
    from saaf.labels.stage import LABELLERS

    on = LABELLERS.digest_config(LabelsConfig(backend="offline"))
    off = LABELLERS.digest_config(LabelsConfig(backend="offline", contents=False))
    assert on != off
