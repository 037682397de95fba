"""What an experiment is: simulated flights, the conditions that pair them, fleets, and the methods compared.

A condition is two flight templates and a parameter preset, run over ``seeds`` flight pairs:
pair k flies A with seed k and B with seed k + SEED_OFFSET_B (another path noise, drift, sensor
noise and, with ``random`` odometry frames, another frame). Non-overlapping conditions fly B
over another world (world seed + k + WORLD_OFFSET): every answer there is a false localisation.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from vista_core.errors import VistaError
from vista_core.params import VistaParams, preset

SEED_OFFSET_B = 1000
WORLD_OFFSET = 100
METHODS = ("vista", "vista-size", "vista-prefilter", "vista-topk", "vista-box", "vista-point", "id-order", "sos-match",
           "orb")
PREFILTER_K = 10  # candidates of B per submap of A: about 10 % of B's windows indoors, a quarter in the forest
ASSOCIATION_K = 3  # descriptor-proposed associations per landmark (benchmarks/association_speed.json)
METHOD_LABELS = {"vista": "VISTA", "vista-size": "VISTA + size term", "vista-prefilter": f"VISTA, prefilter K = {PREFILTER_K}",
                 "vista-topk": f"VISTA, descriptor top-k = {ASSOCIATION_K}",
                 "vista-box": "VISTA, box prompts",
                 "vista-point": "VISTA, point prompts", "id-order": "VISTA, id-ordered submaps",
                 "sos-match": "SOS-Match (style)", "orb": "ORB + RANSAC"}
PROTOCOLS = ("hull_iou", "shared_objects", "center_distance")

# shorter flights over the middle of each world than the defaults, for the two-hour budget (docs/RESULTS.md)
HIGHBAY_FRAMES = 150
FOREST_FRAMES = 200
COVERAGE = 0.6


class ExperimentError(VistaError):
    """An experiment cannot run as asked; the message says why."""


@dataclass(frozen=True)
class Flight:
    """A simulated flight of the benchmark."""

    scene: str
    camera: str = "nadir"
    trajectory: str = "lawnmower"
    season: str | None = None
    seed: int = 0
    world_seed: int = 0
    frames: int | None = None
    odom_frame: str = "random"
    coverage: float = 1.0

    @property
    def name(self) -> str:
        parts = [self.scene, self.season, self.camera, self.trajectory, f"s{self.seed}",
                 f"w{self.world_seed}" if self.world_seed else None, f"f{self.frames}" if self.frames else None,
                 f"c{round(100 * self.coverage)}" if self.coverage < 1 else None,
                 "takeoff" if self.odom_frame == "takeoff" else None]
        return "-".join(p for p in parts if p)


def _slug(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name.replace("/", "-"))


def _params(preset_name: str, overrides: tuple) -> VistaParams:
    changes: dict = {}
    for section, key, value in overrides:
        changes.setdefault(section, {})[key] = value
    return preset(preset_name).replace(**changes) if changes else preset(preset_name)


@dataclass(frozen=True)
class Condition:
    name: str                 # e.g. "highbay-1 nadir/oblique"
    a: Flight                 # templates: flight pair k gets seeds k and k + SEED_OFFSET_B
    b: Flight
    preset: str = "exp1"
    methods: tuple[str, ...] = ("vista", "sos-match", "orb")
    overlapping: bool = True  # False: B flies over another world; every answer is false
    overrides: tuple = ()     # ((section, field, value), ...) over the preset

    @property
    def slug(self) -> str:
        return _slug(self.name)

    def params(self) -> VistaParams:
        return _params(self.preset, self.overrides)

    def flights(self, k: int) -> tuple[Flight, Flight]:
        a = replace(self.a, seed=self.a.seed + k)
        b = replace(self.b, seed=self.b.seed + k + SEED_OFFSET_B)
        if not self.overlapping:
            b = replace(b, world_seed=self.b.world_seed + WORLD_OFFSET + k)
        return a, b


@dataclass(frozen=True)
class FleetCase:
    """Many flights over one world, put in one frame by ``vista fleet`` (the ``fleet`` experiment)."""

    name: str
    flights: tuple[Flight, ...]
    preset: str = "exp1"
    overrides: tuple = ()     # ((section, field, value), ...) over the preset
    tracker: str = "auto"     # or "groundtruth": tracks from the simulated masks (the back end alone)

    @property
    def slug(self) -> str:
        return _slug(self.name)

    @property
    def prompt(self) -> str:
        """The run folders' suffix: the tracker's prompt, or "gt" for the groundtruth tracker."""
        return "gt" if self.tracker == "groundtruth" else "mask"

    def params(self) -> VistaParams:
        return _params(self.preset, self.overrides)


@dataclass(frozen=True)
class Experiment:
    name: str
    conditions: tuple[Condition, ...]
    seeds: int = 10
    tables: tuple[str, ...] = ("localization", "recall", "cost")
    note: str = ""
    fleets: tuple[FleetCase, ...] = ()  # a fleet experiment: these instead of conditions
    online: bool = False                # B streamed against A's map (``experiments.online``) instead of searched
