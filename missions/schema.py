"""The mission schema: typed, frozen, validated configuration for one search mission.

A mission file is YAML with the sections below; every field has a default taken from the
paper (Table 3 for learning, Section 4.4 and 5 for the world) or, where the paper is silent,
from what worked here (docs/missions.md says which is which). Unknown keys are errors, so a
typo never silently falls back to a default.

Frames: positions are local ENU metres around the geodetic ``area.origin``; altitudes in the
``area.altitude`` band are metres above the terrain under the vehicle.
"""

from __future__ import annotations

import math
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

PositiveFloat = Annotated[float, Field(gt=0)]
NonNegFloat = Annotated[float, Field(ge=0)]
Probability = Annotated[float, Field(ge=0, le=1)]
Vec2 = tuple[float, float]
Vec3 = tuple[float, float, float]


class _Section(BaseModel):
    """Base of every section: frozen, no unknown keys, no silent type coercion of strings.

    NaN and infinity are refused: no field has a meaning for them, and a NaN passes every
    range check (all comparisons with it are false).
    """

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True, allow_inf_nan=False)


class GeodeticOrigin(_Section):
    """WGS-84 point that local ENU (0, 0, 0) stands for."""

    lat: Annotated[float, Field(ge=-90, le=90)] = 36.3725
    """Latitude, degrees."""
    lon: Annotated[float, Field(ge=-180, le=180)] = 127.3620
    """Longitude, degrees."""
    alt: float = 60.0
    """Altitude of the origin above the WGS-84 ellipsoid, metres."""


class Box(_Section):
    """Axis-aligned search box in local ENU metres."""

    east: Vec2 = (-50.0, 50.0)
    """(min, max) east, metres."""
    north: Vec2 = (-50.0, 50.0)
    """(min, max) north, metres."""

    @field_validator("east", "north")
    @classmethod
    def _ordered(cls, v: Vec2) -> Vec2:
        if not v[0] < v[1]:
            raise ValueError(f"expected (min, max) with min < max, got {list(v)}")
        return v


class AltitudeBand(_Section):
    """Flight altitudes above the terrain, metres."""

    min: NonNegFloat = 5.0
    max: PositiveFloat = 40.0

    @model_validator(mode="after")
    def _ordered(self) -> AltitudeBand:
        if not self.min < self.max:
            raise ValueError(f"expected min < max, got min={self.min}, max={self.max}")
        return self


class Area(_Section):
    """Where the swarm may fly: a box or a polygon around a geodetic origin."""

    origin: GeodeticOrigin = GeodeticOrigin()
    box: Box | None = Box()
    """Axis-aligned search area; ignored when ``polygon`` is given."""
    polygon: tuple[Vec2, ...] | None = None
    """Vertices (east, north) of a simple polygon, metres; its bounding box is simulated."""
    altitude: AltitudeBand = AltitudeBand()

    @field_validator("polygon")
    @classmethod
    def _enough_vertices(cls, v: tuple[Vec2, ...] | None) -> tuple[Vec2, ...] | None:
        if v is not None and len(v) < 3:
            raise ValueError(f"a polygon needs at least 3 vertices, got {len(v)}")
        return v

    @model_validator(mode="after")
    def _has_shape(self) -> Area:
        # Without this, box: null and no polygon would silently fall back to the default box.
        if self.box is None and self.polygon is None:
            raise ValueError("box: the area needs a box or a polygon, got neither")
        return self

    @property
    def bounds(self) -> tuple[Vec2, Vec2]:
        """((east_min, east_max), (north_min, north_max)) of the area."""
        if self.polygon is not None:
            es = [p[0] for p in self.polygon]
            ns = [p[1] for p in self.polygon]
            return (min(es), max(es)), (min(ns), max(ns))
        box = self.box if self.box is not None else Box()
        return box.east, box.north

    @property
    def surface(self) -> float:
        """Horizontal surface of the area, square metres (shoelace formula for a polygon)."""
        if self.polygon is None:
            (e0, e1), (n0, n1) = self.bounds
            return (e1 - e0) * (n1 - n0)
        pts = self.polygon
        twice = sum(
            xa * yb - xb * ya for (xa, ya), (xb, yb) in zip(pts, pts[1:] + pts[:1], strict=True)
        )
        return abs(twice) / 2

    def contains(self, east: float, north: float) -> bool:
        """True when (east, north) lies in the area (even-odd rule for a polygon)."""
        (e0, e1), (n0, n1) = self.bounds
        if not (e0 <= east <= e1 and n0 <= north <= n1):
            return False
        if self.polygon is None:
            return True
        inside = False
        pts = self.polygon
        for (xa, ya), (xb, yb) in zip(pts, pts[1:] + pts[:1], strict=True):
            if (ya > north) != (yb > north):
                x_cross = xa + (north - ya) * (xb - xa) / (yb - ya)
                if east < x_cross:
                    inside = not inside
        return inside


class Swarm(_Section):
    """The UAVs and how they start (Section 4.4.1: spread evenly, away from the source)."""

    n_uavs: Annotated[int, Field(ge=1, le=1024)] = 3
    spacing: PositiveFloat = 8.0
    """Minimum distance between start positions, metres."""
    min_source_distance: NonNegFloat = 30.0
    """UAVs start at least this far (horizontally) from the gas source, metres."""
    start_altitude: NonNegFloat = 12.0
    """Start altitude above terrain, metres (inside the altitude band)."""
    uav_radius: PositiveFloat = 0.5
    """size_uav of Algorithms 1 and 2: a collision is a clearance below this, metres."""


class Terrain(_Section):
    """Smooth height field from 2D Gaussians (the paper's Fig. 3, after PythonRobotics)."""

    n_hills: Annotated[int, Field(ge=0, le=200)] = 6
    max_height: NonNegFloat = 8.0
    """Peak height of the tallest hill, metres."""
    hill_sigma: Vec2 = (8.0, 20.0)
    """(min, max) standard deviation of a hill, metres."""

    @field_validator("hill_sigma")
    @classmethod
    def _sigma_range(cls, v: Vec2) -> Vec2:
        if not 0 < v[0] <= v[1]:
            raise ValueError(f"expected (min, max) with 0 < min <= max, got {list(v)}")
        return v


class Obstacles(_Section):
    """Tall towers that cannot be overflown: vertical cylinders."""

    count: Annotated[int, Field(ge=0, le=500)] = 8
    radius: PositiveFloat = 1.0
    """Tower radius, metres."""
    source_clearance: NonNegFloat = 6.0
    """No tower closer than this to the gas source, metres."""
    start_clearance: NonNegFloat = 4.0
    """No tower closer than this to a UAV's start position, metres."""


class Source(_Section):
    """A gas source: fixed position, or drawn inside the area with every map."""

    position: Vec2 | None = None
    """(east, north) metres; None draws a new one with every map."""
    height: NonNegFloat = 12.0
    """Height above terrain of the leak, metres."""
    strength: PositiveFloat = 1.0
    """Emission strength (concentration units at the source for the isotropic model)."""


class Plume(_Section):
    """Gas concentration model, and the wind that carries it (docs/plume.md)."""

    model: Literal["isotropic", "gaussian", "intermittent"] = "isotropic"
    """isotropic: c = Q exp(-d / L) (stronger closer, the paper's model); gaussian: a
    time-averaged Gaussian plume advected by wind; intermittent: a turbulent plume whose
    sensors mostly read nothing and sometimes get a hit (Vergassola et al. 2007)."""
    length_scale: PositiveFloat = 15.0
    """L of the isotropic model, metres."""
    wind: Vec2 = (2.0, 0.0)
    """Mean wind (east, north), m/s: carries the gaussian and intermittent plumes, and is
    what the vehicles' wind estimates report (the isotropic field is not carried by it)."""
    wind_direction_std_deg: Annotated[float, Field(ge=0, le=90)] = 0.0
    """Standard deviation of the wind direction's slow wander about the mean, degrees
    (an Ornstein-Uhlenbeck process; the plume swings with it: meander)."""
    wind_direction_tau_s: PositiveFloat = 60.0
    """Correlation time of the direction's wander, seconds."""
    gust_std: NonNegFloat = 0.0
    """Standard deviation of the wind speed's gusts, m/s (Ornstein-Uhlenbeck)."""
    gust_tau_s: PositiveFloat = 5.0
    """Correlation time of the gusts, seconds."""
    sigma_growth: tuple[NonNegFloat, NonNegFloat] = (0.25, 0.15)
    """(horizontal, vertical) plume spread per metre downwind, gaussian model."""
    sigma_initial: PositiveFloat = 2.0
    """Plume spread at the source, metres, gaussian model."""
    upwind_decay: PositiveFloat = 4.0
    """e-folding distance upwind of the source, metres, gaussian model."""
    diffusivity: PositiveFloat = 2.0
    """D, the turbulent diffusivity, m^2/s, intermittent model."""
    lifetime_s: PositiveFloat = 100.0
    """tau, the lifetime of a gas patch before it dilutes below detection, s, intermittent
    model (the plume fades over about |wind| tau downwind)."""
    hit_rate: PositiveFloat = 100.0
    """Hits per second on one sensor per unit of mean concentration, intermittent model
    (4 pi D a for a sensor of radius a, Smoluchowski's capture rate)."""
    sample_time_s: PositiveFloat = 1.0
    """Integration time of one gas reading, s, intermittent model: a reading counts the
    hits in this time (a reading is hits / (hit_rate sample_time_s))."""

    @model_validator(mode="after")
    def _wind_for_gaussian(self) -> Plume:
        # The gaussian plume lies along the wind; with no wind it has no direction and its
        # concentration blows up (swarm_common.plume refuses below the same 1e-6 m/s).
        if self.model == "gaussian" and math.hypot(*self.wind) < 1e-6:
            raise ValueError(
                f"wind: the gaussian model needs a non-zero wind, got {list(self.wind)}"
            )
        return self


class World(_Section):
    """The simulated world: terrain, towers, gas."""

    terrain: Terrain = Terrain()
    obstacles: Obstacles = Obstacles()
    sources: tuple[Source, ...] = (Source(),)
    plume: Plume = Plume()
    map_change_period: Annotated[int, Field(ge=1)] = 20
    """Episodes between map changes (terrain, towers, random source positions)."""

    @field_validator("sources")
    @classmethod
    def _at_least_one(cls, v: tuple[Source, ...]) -> tuple[Source, ...]:
        if len(v) < 1:
            raise ValueError("at least one gas source is needed")
        return v


class Sensors(_Section):
    """Gas sensors on the body (Fig. 4) and the ranging sensor."""

    layout: Literal["edges12", "faces6", "corners8", "custom"] = "edges12"
    """edges12: the 12 cube-edge directions of Fig. 4 (12 sensors + 4 = the paper's 16 state
    values); faces6; corners8; custom: ``offsets``."""
    offsets: tuple[Vec3, ...] | None = None
    """Sensor offsets (east, north, up) from the body centre, metres, for layout custom."""
    body_radius: PositiveFloat = 0.5
    """Distance of each sensor from the body centre, metres."""
    noise_variance: NonNegFloat = 0.0
    """Variance of the zero-mean Gaussian noise on each reading (Section 5.3 sweeps 0-0.6),
    in the units named by ``noise_units``."""
    noise_units: Literal["body_spread", "absolute"] = "body_spread"
    """body_spread: noise standard deviation in units of the spread of true readings across
    the body at ``noise_reference_distance`` from the source (so 0-0.6 is a meaningful
    sweep); absolute: in concentration units."""
    noise_reference_distance: PositiveFloat = 30.0
    """Distance from the source at which ``body_spread`` is measured, metres."""
    ranging_range: PositiveFloat = 15.0
    """Range of the ranging sensor (LiDAR/radar), metres; the extended state's proximity
    feature is 0 beyond it."""
    wind_noise_std: NonNegFloat = 0.3
    """Standard deviation of the error of the autopilot's wind estimate, m/s per horizontal
    component (what WIND / WIND_COV report; the search state reads it)."""
    detection_threshold: PositiveFloat | Literal["auto"] = "auto"
    """Mean reading above which a UAV counts as having detected gas (the search state's
    memory, the shared detections and the cast-and-surge and infotaxis baselines); auto =
    the larger of 3 noise standard deviations of the mean reading and 1/1000 of the
    arrival level."""

    @model_validator(mode="after")
    def _custom_has_offsets(self) -> Sensors:
        if self.layout == "custom":
            if self.offsets is None or len(self.offsets) < 4:
                given = "none" if self.offsets is None else str(len(self.offsets))
                raise ValueError(
                    f"offsets: layout custom needs at least 4 sensor offsets "
                    f"[east, north, up], got {given}"
                )
        elif self.offsets is not None:
            raise ValueError(f"offsets: only read with layout custom, but layout is {self.layout}")
        return self


class Episode(_Section):
    """Episode timing and success."""

    max_steps: Annotated[int, Field(ge=1)] = 100
    """Decision steps per episode."""
    decision_period: PositiveFloat = 1.0
    """Seconds between decisions."""
    speed: PositiveFloat = 2.0
    """Commanded speed of a move action, m/s."""
    physics_rate: PositiveFloat = 10.0
    """Physics steps per second of the point-mass simulation."""
    success_threshold: PositiveFloat = 3.0
    """th_succ: a UAV within this 3D distance of the source has arrived, metres."""
    arrival_concentration: PositiveFloat | Literal["auto"] = "auto"
    """On-board arrival test: mean sensed concentration at or above this declares arrival;
    auto = the plume model's highest concentration at 0.9 th_succ from the source."""
    peer_arrival_fraction: Annotated[float, Field(ge=0.0, le=1.0)] = 0.0
    """The swarm's arrival test: a UAV within ``peer_arrival_radius`` of where a peer
    declared arrival (its shared detection at the arrival level) declares arrival at this
    fraction of the arrival level; 0 (the default) turns it off. The first UAV to arrive
    holds in the small volume where the concentration test fires, and the separation rule
    keeps the next ones out of it (docs/perception.md)."""
    peer_arrival_radius: PositiveFloat = 4.0
    """Metres from a peer's arrival within which the swarm's arrival test applies."""
    arrival_likelihood: Annotated[float, Field(ge=0.0, lt=1.0)] = 0.0
    """The likelihood arrival test (intermittent plume only; 0, the default, turns it
    off): a UAV also declares arrival when the posterior probability that the source lies
    within 0.9 th_succ of it, from the hits of its last 30 readings, reaches this
    (companion.core.likelihood_arrival, docs/perception.md)."""
    arrival_likelihood_readings: Literal["own", "swarm"] = "own"
    """The readings the likelihood arrival test weighs: ``own``, the UAV's last 30;
    ``swarm``, those and each other UAV's last 30 (in flight, shared over the swarm link
    as GAS_READ, docs/payload.md)."""
    likelihood_approach: bool = False
    """The last metres follow the likelihood test's posterior: a UAV that counted a hit in
    its last 5 readings, where the posterior over the source on the test's 1 m grid is sure
    (standard deviation 1.5 m at most), flies toward its mean instead of the policy's move
    (every policy alike, before the safety rules; companion.core.likelihood_arrival).
    Needs the likelihood test on."""
    concentration_arrival: bool = True
    """The concentration test (a mean reading at the arrival level) declares arrival;
    false leaves arrival to the likelihood test (and the swarm's, if on). In an
    intermittent plume one reading reaches the level by chance metres from the source
    (docs/perception.md)."""
    end_on_collision: bool = True
    """A UAV that collides is out for the rest of the episode (crashed)."""


class Learning(_Section):
    """PPO settings; defaults are the paper's Table 3."""

    state: Literal["paper", "extended", "search", "belief", "guided"] = "paper"
    """paper: Algorithm 1 (n_sensors + 4 values); extended: + proximity of the nearest
    object and a gas-level feature; search: extended + the wind, a memory of detections
    and the swarm's shared detections; belief: search + a summary of the UAV's belief over
    where the source is, infotaxis's; guided: belief + the heading infotaxis takes on that
    belief (docs/perception.md)."""
    reward: Literal["paper", "progress"] = "paper"
    """paper: Algorithm 2 (alignment with the sensed gradient); progress: the true distance
    gained towards the source per step, over speed x decision_period (simulation only;
    a live learner without ground truth falls back to Algorithm 2), with the same
    collision and arrival terms."""
    actor_hidden: tuple[int, ...] = (256, 256, 256)
    critic_hidden: tuple[int, ...] = (256, 256, 256)
    learning_rate: PositiveFloat = 3e-4
    horizon: Annotated[int, Field(ge=1)] = 20
    minibatch_size: Annotated[int, Field(ge=1)] = 5
    epochs: Annotated[int, Field(ge=1)] = 4
    gamma: Probability = 0.99
    gae_lambda: Probability = 0.95
    clip_coef: PositiveFloat = 0.2
    vf_coef: NonNegFloat = 0.5
    ent_coef: NonNegFloat = 0.0
    """Entropy bonus; the paper uses none."""
    max_grad_norm: PositiveFloat | None = 0.5
    """Per-agent gradient-norm clip (CleanRL's default); null disables it."""
    normalize_advantages: bool = False
    """Per-minibatch advantage normalization; off, since a minibatch is 5 samples."""
    reward_clip: PositiveFloat = 0.1
    """val_clip of Algorithm 2: a shaping reward is pushed to at least this magnitude."""
    collision_reward: float = -2.0
    arrival_reward: float = 1.0
    train_arrival: Literal["truth", "onboard"] = "truth"
    """The arrival test of offline training: truth (within th_succ of the source, the
    paper's) or onboard (the concentration test a live flight uses, so the policy learns
    to go where that test fires: in a wind-carried plume, the downwind side of the source)."""
    arrival_paid: Literal["declared", "within"] = "declared"
    """Offline training: which arrivals earn the arrived state's value, every declared one
    (the default) or only those within th_succ of the source (simulation only: with the
    on-board test in training, a false declaration then ends the search unpaid, and with
    the progress reward a stay within th_succ earns ``arrival_reward`` before the test
    fires, as a stay at the target)."""
    episodes: Annotated[int, Field(ge=1)] = 1000
    """Training episodes of ``companion train`` without ``--episodes`` (1000: enough for
    >= 95% success on unseen maps of the paper's mission)."""
    guided_belief: Literal["own", "shared"] = "own"
    """The guided state's infotaxis belief: each UAV's own, from its own readings, or the
    swarm's, from every UAV's readings (in flight each companion shares every reading
    over the swarm link, ``GAS_READ``, and keeps its copy of that belief; docs/perception.md)."""
    warm_start: Literal["none", "infotaxis", "gradient"] = "none"
    """Offline training: start every model from a fit to infotaxis's (or gradient
    following's) flights (imitation of its actions, the critic fitted to their returns)
    before PPO (none: from scratch; companion.offline.warm_start)."""
    warm_start_episodes: Annotated[int, Field(ge=1)] = 60
    """Infotaxis episodes flown for the warm start."""
    warm_start_epochs: Annotated[int, Field(ge=1)] = 20
    """Passes of the warm start's supervised fit over those episodes' steps."""
    validation_maps: Annotated[int, Field(ge=0)] = 0
    """Offline training: maps (episodes, greedy actions, the on-board arrival test) on which
    the global model is scored every ``validation_period`` episodes and after its warm
    start; the best scored is the one saved (0: the last model, unscored). The maps come
    from their own seed stream, disjoint from training's and evaluation's."""
    validation_period: Annotated[int, Field(ge=1)] = 50
    """Training episodes between two validations (``validation_maps``)."""
    validation_background: bool = True
    """Fly the validations in a worker process while training goes on (the same scores;
    training waits only for the last), where the run scores during training (more
    episodes than ``validation_period``); false: in line."""
    torch_threads: Annotated[int, Field(ge=1)] = 1
    """torch intra-op threads; 1 by default (two collapse when the other core is busy)."""

    @field_validator("actor_hidden", "critic_hidden")
    @classmethod
    def _widths(cls, v: tuple[int, ...]) -> tuple[int, ...]:
        if not v or any(w < 1 for w in v):
            raise ValueError(f"expected one or more positive layer widths, got {list(v)}")
        return v

    @model_validator(mode="after")
    def _minibatch_fits(self) -> Learning:
        # A minibatch is drawn from one horizon's samples; a bigger one cannot be filled.
        if self.minibatch_size > self.horizon:
            raise ValueError(
                f"minibatch_size: {self.minibatch_size} exceeds horizon {self.horizon}: a "
                f"minibatch is drawn from the samples of one horizon"
            )
        return self


class FedServer(_Section):
    """How the live federation server (``fedserver serve``) runs its rounds.

    The offline trainer's simulated channel reads only the ``federation`` fields above
    this section; these settings matter when the weights travel over HTTP.
    """

    mode: Literal["sync", "async"] = "sync"
    """``sync``: rounds as in the paper (select, wait, aggregate). ``async``: buffered,
    aggregate every ``async_buffer`` arriving updates, stale ones weighted down."""
    round_deadline_s: PositiveFloat = 30.0
    """Seconds a synchronous round waits for its selected UAVs."""
    round_deadline_from: Literal["first_upload", "open"] = "first_upload"
    """When the deadline of a round that has uploads starts: ``first_upload`` (a round
    closes ``round_deadline_s`` after its first accepted upload, so the UAVs of one sortie
    land in one round however long the sortie flew) or ``open`` (after the round opened).
    A round with no upload closes, without a model, ``round_deadline_s`` after it opened
    either way."""
    quorum: Annotated[int, Field(ge=1)] = 1
    """Uploads a round needs at its deadline to aggregate; fewer, and the round closes
    without a new model."""
    async_buffer: Annotated[int, Field(ge=1)] = 3
    """Updates per aggregation in async mode (K)."""
    staleness_exponent: NonNegFloat = 0.5
    """An update s versions behind weighs (1 + s)^-exponent times its experience."""
    max_staleness: Annotated[int, Field(ge=0)] | None = None
    """Most versions an update's base may lag the current model; null: any published one."""
    max_update_ratio: PositiveFloat = 1.0
    """Largest accepted ||update - base|| / ||base|| (L2 over all tensors)."""
    max_body_bytes: Annotated[int, Field(ge=1024)] = 16 * 1024 * 1024
    """Largest accepted request body, bytes (a body is also refused when it is larger than
    the model it claims to be could be, whatever this says)."""
    max_experience: Annotated[float, Field(gt=0, allow_inf_nan=False)] = 1e9
    """Largest accepted experience weight (``X-Experience``, environment steps)."""
    body_timeout_s: PositiveFloat = 30.0
    """Seconds an upload's body may take to arrive, and an upload may wait for a slot."""
    max_uploads_per_client: Annotated[int, Field(ge=1)] = 2
    """Uploads one client may have in progress at once; more are refused 429."""
    max_uploads_in_flight: Annotated[int, Field(ge=1)] = 4
    """Uploads whose bodies are read or decoded at once, all clients together; more wait."""
    max_concurrent_decodes: Annotated[int, Field(ge=1)] = 2
    """Uploads decoded and checked at once (CPU work, a model's memory each)."""
    selection_seed: int = 0
    """Seed of the per-round draw of participants; a restart draws the same UAVs."""
    keep_models: Annotated[int, Field(ge=1)] | None = None
    """Published models kept on disk and servable (the newest N); null keeps every one."""


class Byzantine(_Section):
    """UAVs that send adversarial updates, for measuring the robust strategies (the
    simulated channel applies them; the live server never does)."""

    attackers: Annotated[int, Field(ge=0)] = 0
    """How many UAVs (the last ones) send adversarial updates instead of their own."""
    attack: Literal["sign_flip", "scaled", "random", "stale"] = "sign_flip"
    """``sign_flip``: base - (update - base); ``scaled``: that, stretched to the norm bound;
    ``random``: base plus a random direction at the bound; ``stale``: the first global
    model again. Every one is kept within ``server.max_update_ratio`` of the base."""


class Federation(_Section):
    """Federated averaging and the lossy channel (Sections 4.2, 5.4-5.6)."""

    round_period: Annotated[int, Field(ge=1)] = 1
    """Episodes between aggregation rounds."""
    participation_ratio: Annotated[float, Field(gt=0, le=1)] = 1.0
    upload_loss: Probability = 0.0
    """Probability that one upload over one path is lost."""
    download_loss: Probability = 0.0
    """Probability that the global model's download to one UAV is lost."""
    send_paths: Annotated[int, Field(ge=1, le=8)] = 1
    """Independent paths each upload is sent over (duplicates removed at the server)."""
    strategy: Literal["fedavg", "median", "trimmed_mean", "krum", "multi_krum", "clipped_mean"] = (
        "fedavg"
    )
    trim_ratio: Annotated[float, Field(ge=0, lt=0.5)] = 0.1
    """Share trimmed from each end, trimmed_mean."""
    krum_byzantine: Annotated[int, Field(ge=0)] = 1
    """Updates krum and multi_krum assume adversarial (their f)."""
    byzantine: Byzantine = Byzantine()
    """Simulated adversarial UAVs (the in-process channel only)."""
    server: FedServer = FedServer()
    """The live server's round settings (``fedserver serve``)."""


class Safety(_Section):
    """Limits between the policy and the autopilot, and what the live agent does when
    something fails. One home for every safety setting: ``companion train``, ``evaluate``,
    ``fly``, ``experiment`` and ``demo`` all read them from here (``--set safety.FIELD=V``),
    and ``--no-safety`` turns the two rules off (the paper has neither; the bundled
    ``paper_bare`` mission is the paper's setting with them off)."""

    max_speed: PositiveFloat = 5.0
    """m/s."""
    max_accel: PositiveFloat = 3.0
    """m/s², point-mass model."""
    geofence_margin: NonNegFloat = 2.0
    """Metres inside the area edge where setpoints are clipped."""
    min_separation: NonNegFloat = 2.0
    """Centre-to-centre distance the separation rule keeps between UAVs, metres."""
    separation_rule: bool = True
    """A move that would bring a UAV within min_separation of another is replaced by the
    nearest safe move (or stay). On by default: without it, 19.7% of UAVs collide on
    unseen maps (docs/results.md)."""
    obstacle_rule: bool = True
    """A move that would come within uav_radius + obstacle_margin of the nearest ranged
    object (horizontally) is replaced by the nearest safe move (or stay). On by default."""
    obstacle_margin: NonNegFloat = 1.0
    """Clearance the obstacle rule keeps beyond the UAV's radius, metres."""
    battery_rtl_percent: Annotated[int, Field(ge=0, le=100)] = 20
    """Live flight: at or below this battery level the companion sends the vehicle home
    (RTL); 0 never does."""
    link_timeout_s: PositiveFloat = 3.0
    """Live flight: vehicle seconds without the autopilot's HEARTBEAT after which the link
    counts as lost and the companion stops commanding (the autopilot's own failsafes act)."""
    link_timeout_wall_s: NonNegFloat = 1.0
    """...and at least this many wall seconds: a busy host that stalls a simulator (and so
    its heartbeats) for a moment at speedup 10 is not a lost link."""
    stale_s: PositiveFloat = 1.5
    """Live flight: a position or gas reading older than this many vehicle seconds makes
    the companion hold instead of deciding on it."""


NO_SAFETY: dict[str, object] = {"safety.separation_rule": False, "safety.obstacle_rule": False}
"""Mission overrides of ``--no-safety``: the paper's setting, without our two rules."""


class Mission(_Section):
    """One search mission."""

    name: Annotated[str, Field(min_length=1)] = "mission"
    description: str = ""
    area: Area = Area()
    swarm: Swarm = Swarm()
    world: World = World()
    sensors: Sensors = Sensors()
    episode: Episode = Episode()
    learning: Learning = Learning()
    federation: Federation = Federation()
    safety: Safety = Safety()

    @model_validator(mode="after")
    def _consistent(self) -> Mission:
        (e0, e1), (n0, n1) = self.area.bounds
        band = self.area.altitude
        if not band.min <= self.swarm.start_altitude <= band.max:
            raise ValueError(
                f"swarm.start_altitude: {self.swarm.start_altitude} is outside the altitude "
                f"band [{band.min}, {band.max}]"
            )
        for i, src in enumerate(self.world.sources):
            if not band.min <= src.height <= band.max:
                raise ValueError(
                    f"world.sources.{i}.height: {src.height} is outside the altitude band "
                    f"[{band.min}, {band.max}]: no UAV could reach it"
                )
            if src.position is not None and not self.area.contains(*src.position):
                raise ValueError(
                    f"world.sources.{i}.position: {list(src.position)} is outside the search "
                    f"area (east {e0}..{e1}, north {n0}..{n1})"
                )
        self._check_swarm_fits()
        if self.episode.arrival_likelihood and self.world.plume.model != "intermittent":
            raise ValueError(
                "episode.arrival_likelihood: the likelihood arrival test needs "
                f"world.plume.model intermittent (its Poisson hits), not {self.world.plume.model}"
            )
        ep = self.episode
        if not (ep.concentration_arrival or ep.arrival_likelihood or ep.peer_arrival_fraction):
            raise ValueError(
                "episode.concentration_arrival: false leaves no on-board arrival test; "
                "set episode.arrival_likelihood (or episode.peer_arrival_fraction)"
            )
        if ep.likelihood_approach and not ep.arrival_likelihood:
            raise ValueError(
                "episode.likelihood_approach: true needs the likelihood arrival test on "
                "(episode.arrival_likelihood > 0)"
            )
        if ep.arrival_likelihood_readings == "swarm" and not ep.arrival_likelihood:
            raise ValueError(
                "episode.arrival_likelihood_readings: swarm needs the likelihood arrival "
                "test on (episode.arrival_likelihood > 0)"
            )
        if self.episode.speed > self.safety.max_speed:
            raise ValueError(
                f"episode.speed: {self.episode.speed} exceeds safety.max_speed "
                f"{self.safety.max_speed}"
            )
        return self

    def _check_swarm_fits(self) -> None:
        """More UAVs than the area holds at the spacing, outside the source's keep-out."""
        usable = self.area.surface - math.pi * self.swarm.min_source_distance**2
        per_uav = self.swarm.spacing**2
        capacity = max(0, int(usable / per_uav))
        if self.swarm.n_uavs > capacity:
            raise ValueError(
                f"swarm.n_uavs: {self.swarm.n_uavs} UAVs do not fit: the area outside "
                f"min_source_distance {self.swarm.min_source_distance} m holds about "
                f"{capacity} UAVs at spacing {self.swarm.spacing} m"
            )
