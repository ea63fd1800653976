"""Shape families: parameterised generators of real product styles, per NOCS category.

Each category has the ``classic`` family (the shapes of the default world) and styles of real
products (DSLR and compact cameras, barrel mugs, wedge laptops, ...). Some families are
*held out*: no training world draws them, so a world of them measures how a model generalises to
styles it has never seen (docs/data.md, "Shape families"). Others are for *calibration* only:
neither a training nor a validation world draws them, so a confidence fitted on them has seen
estimates of styles the model never trained on, as a robot's objects are. A world picks its
families with one of the :data:`SELECTIONS`:

- ``classic``: the classic family only (the default world);
- ``train``: the classic family and every family that is neither held out nor for calibration;
- ``heldout``: the held-out families only;
- ``calibration``: the calibration-only families only;
- ``all``: every family;
- ``none``: no procedural shapes (a world of the user's own meshes, ``data.world.meshes``).

Selections join with ``+``: ``train+calibration`` draws the families of both.

Every generator takes a numpy Generator and returns ``(parts, part_ids, params)``; the mesh is
centred on its bounding box afterwards (:func:`rfmpose.data.meshes.make_mesh`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

from rfmpose.data.shapes import cameras, classic, laptops, mugs, vessels
from rfmpose.errors import UserError

SELECTIONS = ("classic", "train", "heldout", "calibration", "all", "none")
#: The roles of a family: which selection draws it (``all`` draws every one).
ROLES = ("train", "heldout", "calibration")


@dataclass(frozen=True)
class Family:
    """One style of a category.

    Attributes:
        name: Unique within its category.
        build: ``rng -> (parts, part_ids, params)``.
        role: ``train`` (drawn by ``train`` worlds), ``heldout`` (only by ``heldout`` worlds) or
            ``calibration`` (only by ``calibration`` worlds).
    """

    name: str
    build: Callable
    role: str = "train"

    def __post_init__(self) -> None:
        if self.role not in ROLES:
            raise ValueError(f"family {self.name}: role {self.role!r}; expected one of {', '.join(ROLES)}")

    @property
    def heldout(self) -> bool:
        """Drawn only by a ``heldout`` world."""
        return self.role == "heldout"

    @property
    def description(self) -> str:
        """The first line of the generator's docstring."""
        return (self.build.__doc__ or "").strip().splitlines()[0]


def _families(*families: Family) -> dict[str, Family]:
    return {f.name: f for f in families}


#: Category → family name → :class:`Family`.
FAMILIES: dict[str, dict[str, Family]] = {
    "bottle": _families(Family("classic", classic.classic_bottle), Family("wine", vessels.wine_bottle),
                        Family("beer", vessels.beer_bottle), Family("jug", vessels.jug_bottle),
                        Family("pump", vessels.pump_bottle, "heldout"),
                        Family("sauce", vessels.sauce_bottle, "calibration")),
    "bowl": _families(Family("classic", classic.classic_bowl), Family("salad", vessels.salad_bowl),
                      Family("footed", vessels.footed_bowl), Family("rimmed", vessels.rimmed_bowl, "heldout"),
                      Family("deep", vessels.deep_bowl, "calibration")),
    "camera": _families(Family("classic", classic.classic_camera), Family("dslr", cameras.dslr_camera),
                        Family("compact", cameras.compact_camera),
                        Family("mirrorless", cameras.mirrorless_camera, "heldout"),
                        Family("action", cameras.action_camera, "heldout"),
                        Family("instant", cameras.instant_camera, "calibration")),
    "can": _families(Family("classic", classic.classic_can), Family("drink", vessels.drink_can),
                     Family("tin", vessels.food_tin), Family("ribbed", vessels.ribbed_tin, "heldout"),
                     Family("paint", vessels.paint_can, "calibration")),
    "laptop": _families(Family("classic", classic.classic_laptop), Family("thin", laptops.thin_laptop),
                        Family("thick", laptops.thick_laptop), Family("wedge", laptops.wedge_laptop, "heldout"),
                        Family("gaming", laptops.gaming_laptop, "calibration")),
    "mug": _families(Family("classic", classic.classic_mug), Family("straight", mugs.straight_mug),
                     Family("tapered", mugs.tapered_mug), Family("barrel", mugs.barrel_mug, "heldout"),
                     Family("conical", mugs.conical_mug, "heldout"), Family("cup", mugs.cup_mug, "calibration")),
}


def check_selection(selection: str) -> str:
    """``selection`` if it is one of :data:`SELECTIONS` or a ``+``-join of them, else a one-line error."""
    parts = selection.split("+")
    if any(p not in SELECTIONS for p in parts) or (len(parts) > 1 and "none" in parts):
        raise UserError(f"world families={selection!r}; expected one of {', '.join(SELECTIONS)} "
                        "or a '+'-join of them (none alone)")
    return selection


def family_names(category: str, selection: str) -> list[str]:
    """The families of ``category`` that ``selection`` draws, in a fixed order."""
    fams = FAMILIES[category]
    parts = check_selection(selection).split("+")
    if parts == ["none"]:
        return []
    roles = {"train", "heldout", "calibration"} if "all" in parts else set(parts) - {"classic"}
    return [n for n, f in fams.items() if f.role in roles or (n == "classic" and "classic" in parts)]
