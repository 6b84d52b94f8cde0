"""Configuration: one frozen dataclass per stage, composed into :class:`BuildConfig`.

Presets (``fast``, ``balanced``, ``high``) are entries of :data:`PRESETS`; the CLI is the only
argv parser and the resolved config is written into every report.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from avatar.errors import ConfigError


@dataclass(frozen=True)
class InputConfig:
    """Image loading limits."""

    max_pixels: int = 40_000_000  #: decompression-bomb guard (pixels)
    min_side: int = 64  #: shorter side below this cannot hold a person (pixels)
    max_side: int = 1024  #: images are downscaled to this longer side before detection (pixels)


@dataclass(frozen=True)
class DetectConfig:
    """MediaPipe detection settings (offline models only)."""

    min_pose_confidence: float = 0.5
    min_face_confidence: float = 0.5
    keypoint_visibility: float = 0.5  #: a keypoint with lower visibility constrains nothing
    max_people: int = 6
    face_mesh_crop: int = 256  #: face crops are resized to this side before the 478-point mesh


FRAMINGS = ("auto", "bust", "full")


@dataclass(frozen=True)
class PlanConfig:
    """Thresholds of the scene plan."""

    face_detail_min_px: float = 80.0  #: face height (pixels) below which no detail stage runs
    closeup_face_fraction: float = 0.25  #: face height / image height above which: a close-up
    #: the avatar's extent: "auto" (a bust for face close-ups and upper-body photos, the whole
    #: body when the legs are seen), "bust" (head, neck and shoulders down to what the photo
    #: shows, always) or "full" (the whole body, always)
    framing: str = "auto"

    def __post_init__(self):
        if self.framing not in FRAMINGS:
            raise ConfigError(f"unknown framing {self.framing!r}: choose one of "
                              f"{', '.join(FRAMINGS)}")


@dataclass(frozen=True)
class FitConfig:
    """Body fit (Anny phenotypes, pose and an orthographic camera)."""

    seed: int = 0
    threads: int | None = 1  #: BLAS threads of the fit's array maths (None: leave the setting)
    iterations_camera: int = 40  #: stage 1: camera and global orientation
    iterations_full: int = 100  #: stage 2: everything
    learning_rate: float = 0.03
    shape_lr_factor: float = 3.0  #: phenotypes move this much faster than pose
    grad_clip: float = 1.0
    silhouette_size: int = 160  #: the mask's longer side (pixels) for the silhouette terms
    silhouette_samples: int = 800  #: mask pixels sampled for the coverage term
    #: the coverage term's Geman-McClure scale (a fraction of the photo's longer side; None:
    #: squared distances): an outline farther than this from the body pulls it no harder
    silhouette_cover_rho: float | None = None
    vertex_samples: int = 2500  #: body vertices used by the silhouette terms
    #: the full stage's rest body from a first-order expansion in the phenotypes, made again
    #: when they move this far (max abs change); 0: made again at every step (the value then
    #: exact, the phenotypes' gradient from its forward differences)
    shape_linear_tolerance: float = 0.05
    w_keypoints: float = 1.0
    w_silhouette: float = 1.0
    w_pose_prior: float = 0.02
    w_shape_prior: float = 0.02
    w_upright: float = 1.0
    #: the upright prior leaves free this share of the lean (sin squared of its angle from the
    #: vertical) that the world landmarks give the torso's sides: a person bending forward
    #: leans from the hips, which the prior on the pelvis would hold up; 0: upright always
    #: (60 held-out people: vertex error 4.43 / 4.69 -> 4.25 / 4.63 cm, the 11 bending ones
    #: 5.26 -> 4.97; benchmarks/fit)
    upright_world_lean: float = 1.0
    depth_prior_factor: float = 4.0  #: pose prior multiplier on rotations about anny X (pitch)
    #: the same on the bones whose limb the world-landmark term directs (arms, legs, feet,
    #: spine; the clavicles, neck and head keep ``depth_prior_factor``; benchmarks/fit)
    depth_prior_factor_world: float = 1.0
    #: a limb bone none of whose keypoints the photo shows (the upper arm without its elbow,
    #: the forearm without its wrist, the clavicle without its shoulder) is held to a relaxed
    #: pose (arms at the sides: ``avatar.fitting.body.RELAXED_POSE``) by this multiple of its
    #: pose prior; 0: not held (its plain prior, towards Anny's rest A-pose)
    unseen_limb_prior: float = 0.0
    #: a face close-up's fit takes these for ``silhouette_cover_rho`` and ``unseen_limb_prior``
    #: (:func:`avatar.stages.plan.fit_config`):
    #: a mask that bleeds into the background beside the neck lifted the shoulders and the
    #: arms below the frame into wings (benchmarks/bust/wings, 100 held-out heads: the bust's
    #: surface more than 3 cm outside the true body 35% -> 22%);
    #: full-body fits keep the two above (60 held-out people, both on: vertex error 4.34 ->
    #: 4.37 cm median; the THuman-layout subset: fitted-body P2S 3.38 -> 3.44)
    closeup_cover_rho: float | None = 0.1
    closeup_unseen_limb_prior: float = 25.0
    #: MediaPipe's world landmarks: weight of the limb-direction term (0: unused)
    w_world: float = 1.0
    world_rho: float = 1.0  #: its Geman-McClure scale (unit-vector difference; ~60 degrees)
    world_depth_scale: float = 0.9  #: their depth, scaled (0.88 fits synthetic renders best)
    #: the limb-direction network that corrects them (registry name; None: MediaPipe's own)
    lift_network: str | None = "limb_lift"
    world_min_visibility: float = 0.3  #: limbs whose ends are less visible are left out
    world_depth_only: bool = False  #: compare only each limb direction's depth component
    world_final: float = 0.1  #: the term's weight at the fit's last step, a fraction of its start
    #: the shape network whose phenotype estimate starts the fit and centres its shape prior
    #: (registry name; None: the population's middle, 0.5 each). Off: on held-out people its
    #: better phenotypes (error 0.218 against 0.267) gave no closer body (benchmarks/fit)
    shape_network: str | None = None
    w_shape_estimate: float = 0.1  #: the shape prior's weight when it pulls to that estimate
    w_face_head: float = 0.0  #: the face mesh's orientation on the head bone (0: unused)
    #: MediaPipe's hand points (index and pinky knuckles) against the body's finger bones, in
    #: the keypoint term, each at this weight (0: unused): they turn the forearm about its axis
    w_hands: float = 0.3
    iterations_offsets: int = 60  #: stage 3: offsets along the normals (clothes, hair); 0: none
    max_offset: float = 0.06  #: metres outwards
    max_inset: float = 0.015  #: metres inwards
    w_offset_smooth: float = 0.3
    w_offset_silhouette: float = 5.0  #: the clothes follow the silhouette; the body, keypoints
    w_offset_size: float = 0.01


@dataclass(frozen=True)
class BodyNetConfig:
    """The body network (pixel-aligned implicit surface over the fitted body)."""

    enabled: bool = True  #: use the network where the plan allows and one is installed
    network: str = "body_pifu"  #: registry name (``models/registry.json``)
    resolution: int = 256  #: grid cells across the crop (the dense-grid equivalent)
    #: ... but no cell finer than this (metres; 0: none): a crop that holds a small person
    #: (crouching, or a child) would otherwise get finer cells than the simplified surface
    #: keeps (``max_faces``), at the square of the cost (the occupancy's filter keeps its
    #: width in the crop; benchmarks/body/voxel_floor)
    min_voxel_m: float = 0.005
    coarse: int = 64  #: cells across the crop of the first, fully evaluated octree level
    band: int = 1  #: coarse cells around the surface that are refined too
    octree: bool = True  #: False: evaluate the dense grid (the reference procedure)
    skip_outside_mask: bool = True  #: points outside the (dilated) silhouette are outside, unqueried
    mask_margin_px: int = 3  #: the silhouette grown by this many crop pixels before that test
    garment_reach: bool = True  #: nothing farther out than garments reach (GARMENT_REACH_M)
    #: the network's logit is lowered by this much per metre that a point lies farther than
    #: ``body_prior_free_m`` outside the fitted body (0: off): far from the body only a confident
    #: network keeps surface there (the defaults of the prior and the filter were chosen on 5
    #: synthetic subjects x 3 views, benchmarks/body/regularise)
    body_prior_per_m: float = 60.0
    body_prior_free_m: float = 0.03  #: metres outside the body where the network alone decides
    #: ... or this share of the garment reach of the nearest limb (GARMENT_REACH_M), if more
    #: (skirts and long hair reach far from the legs and the head; sleeves do not)
    body_prior_reach_share: float = 0.3
    #: the logit is pulled towards the fitted body with its clothing offsets: lowered by this
    #: much per metre outside that surface, raised as much inside (0: off), ... (held-out
    #: synthetic people, benchmarks/body/regularise: normal error 0.226 -> 0.199, stray surface
    #: 10.5% -> 6.0%, Chamfer 2.32 -> 2.20, P2S 2.04 -> 2.24)
    offsets_pull_per_m: float = 15.0
    #: ... up to this distance from it (metres): the pull is at most
    #: ``offsets_pull_per_m * offsets_pull_within_m``, and a confident network outweighs it
    offsets_pull_within_m: float = 0.1
    #: Gaussian filter (cells of ``resolution`` across the crop; 0: off) of the occupancy before
    #: marching cubes: terraces and fins a few cells thick go; about 8 mm at every preset's
    #: resolution
    smooth_cells: float = 1.5
    #: the filter's width across (crop x and depth) as a share of ``smooth_cells`` (along the
    #: photo's vertical): wide across, it thins the silhouette's edges
    smooth_sideways: float = 0.33
    #: after the filter, the level that keeps the inside's volume instead of the zero level (off:
    #: it put back the fins' volume all over the surface; Chamfer 3.614 -> 3.715 measured)
    smooth_keep_volume: bool = False
    #: Taubin smoothing of the extracted surface (iterations; 0: off): held-out synthetic
    #: people's creases 2.3% -> 1.0%, normal error 0.236 -> 0.230, Chamfer 2.322 -> 2.349
    surface_smooth_iterations: int = 30
    #: part the surface where two body parts touch (a forearm on the waist, the thighs), each
    #: side closed by its own cap, so re-posing them apart pulls no web
    #: (:mod:`avatar.geometry.contact`; benchmarks/body/contacts: ryota's edges stretched over
    #: 2x 0.41% -> 0.17%, worst 76x -> 15x; held-out synthetic 0.28% -> 0.17%; creases +0.4
    #: points, geometry unchanged)
    part_contacts: bool = True
    #: only surface vertices this near the fitted body (metres) can belong to a contact
    contact_near_m: float = 0.06
    #: a surface edge is a contact when its ends lie on body points farther apart than this
    #: along the body (metres), though nearer in space
    contact_span_m: float = 0.08
    #: ... or than this, for an edge whose ends lie on two limbs (an upper arm pressed on the
    #: chest below the armpit: 3-7 cm round it along the body); joints keep their few cm
    contact_across_m: float = 0.05
    #: after the parting, cut every handle of the surface (a tunnel through a coat's hem, a
    #: ring the contacts did not part) whose shortest loop is under this many metres, so the
    #: avatar is a sphere (:mod:`avatar.geometry.topology`); None keeps the handles
    handle_max_m: float | None = 0.5
    max_faces: int = 30_000  #: simplify the surface to about this many faces
    threads: int = 2  #: onnxruntime threads


@dataclass(frozen=True)
class FaceConfig:
    """The face stages: regressor, landmark fit, detail displacement and fusion into the body."""

    enabled: bool = True  #: run the face stages where the plan allows
    regressor: str = "face_regressor"  #: registry name of the regressor (``models/registry.json``)
    detail_network: str = "face_detail"  #: registry name of the detail network
    #: predict the detail displacement where the face is large enough. Off: the shipped detail
    #: network learned a photo-independent map (0.0234 -> 0.0221 mm on synthetic heads with
    #: detail, 0.0039 -> 0.0062 mm without; benchmarks/faces/detail.md) while the refinement it
    #: needs multiplies the faces by ~4.7 and costs ~1 s.
    detail: bool = False
    identity_components: int = 40  #: identity coefficients the landmark fit may move
    iterations_rigid: int = 30  #: fit stage 1: head rotation and position only
    iterations: int = 90  #: fit stage 2: everything
    learning_rate: float = 0.04
    landmark_sigma: float = 0.02  #: expected landmark noise, fraction of the inter-ocular distance
    robust_rho: float = 0.08  #: Geman-McClure scale, fraction of the inter-ocular distance
    #: weight of MediaPipe's relative landmark depths; 0 (unused): 0.05-0.2 raised the NoW error
    #: on synthetic heads (benchmarks/faces/fit_tuning.md)
    w_depth: float = 0.0
    w_identity: float = 20.0  #: Gaussian prior on the identity coefficients (~N(0, 1))
    #: the same prior, centred on the regressor's identity, when the fit starts from it
    w_identity_start: float = 80.0
    w_expression: float = 10.0  #: Gaussian prior on the facial-action weights
    w_eyes: float = 10.0  #: prior on the gaze rotations (radians)
    max_gaze: float = 0.6  #: radians, bound of each gaze rotation component
    min_crop_inside: float = 0.5  #: skip the face when less of its crop than this is in the photo
    morph_targets: tuple[str, ...] = (
        "jawOpen", "mouthSmileLeft", "mouthSmileRight", "eyeBlinkLeft", "eyeBlinkRight",
        "browInnerUp", "mouthPucker", "mouthFunnel")  #: facial actions exported as glTF morph targets
    blend_width: float = 0.025  #: metres over which the fused face blends into the body
    #: the landmark fit takes the body fit's camera scale, so that the face's size is its
    #: identity's. Off: the fit estimates the face's own scale and the head is placed scaled
    #: by its ratio to the body's (the report's ``face.scale_to_body``; 0.79-0.98 on the
    #: real photos). A close-up's body camera is off by 10% or more (median ratio 1.10 on
    #: synthetic heads), and the identity bent to that size raised the fused avatar's NoW-style
    #: error from 1.02 to 1.10 mm (benchmarks/faces/scale)
    share_scale: bool = False
    #: BLAS threads of the landmark fit (its arrays are small): one makes it the same, bit for
    #: bit, whatever threads a process was given (a Ray worker, a batch worker); None: as set
    threads: int | None = 1


@dataclass(frozen=True)
class HairConfig:
    """The head beyond the face on the fitted body's surface (:mod:`avatar.stages.hair`): the
    face model's skull and a hair shell from the silhouette."""

    enabled: bool = True  #: run where the plan allows (the body network does not run)
    max_thickness: float = 0.10  #: metres, the most the hair shell adds anywhere
    #: metres, the most the shell takes away where the photo's head is narrower than the skull
    max_shrink: float = 0.015
    #: metres: under a shell this thick what stands out of the skull (the ears) is pressed
    #: into the hair, under thinner hair less (0: the ears ride on the shell)
    ear_cover: float = 0.02


BACK_FILLS = ("completed", "projected", "mean")
BAND_COLOURS = ("mode", "trimmed_mean")
HEAD_SKINS = ("harmonic", "median")


@dataclass(frozen=True)
class TextureConfig:
    """UV texture baking."""

    size: int = 1024  #: texture side (pixels)
    #: what texels the photo does not show well take: "completed" (each body region's colours
    #: seen in the photo, banded along the region, its left/right twin or its neighbour where
    #: it is unseen, neutral clothing and shoes where nothing of it is seen; blended by how
    #: well each texel is seen), "projected" (the front colour through the body) or "mean"
    #: (each part's mean colour)
    back_fill: str = "completed"
    #: with ``completed``: the photo's weight rises from 0 to 1 as the surface normal's
    #: component toward the camera goes from the first value to the second (grazing surface
    #: takes the completion, not a streak) ...
    facing: tuple[float, float] = (0.1, 0.3)
    #: the same ramp on the head, steeper: a face turned away streaks the most
    head_facing: tuple[float, float] = (0.25, 0.55)
    #: ... and from the silhouette's edge to this share of the person's height inside it
    edge_fraction: float = 0.004
    #: where a texel is visible but seen badly, the photo's colour averaged over the person's
    #: pixels with a Gaussian of this share of the person's height (0: the region's
    #: completion instead)
    local_blur: float = 0.01
    #: ... only where the surface turns away from the camera by at most this much more than
    #: the facing ramp's low end (normal components), fading to the completion beyond: farther
    #: round, the surface's texels all project onto the few pixels at the silhouette's edge and
    #: the blurred colour runs across them in streaks (the side of a face). None: everywhere
    #: visible
    local_reach: float | None = 0.1
    #: the facing ramps read the surface normal interpolated across each face from its
    #: vertices' (smooth, the ramp's edge follows the surface) rather than the face's own
    #: (the edge a staircase of triangles)
    smooth_normals: bool = True
    #: behind the body, this share of the completion is the photo's colour at the texel's
    #: projection, blurred with a Gaussian of ``back_blur`` x the person's height (the front's
    #: garment layout without its prints); 0: the bands alone
    back_projection: float = 0.0
    back_blur: float = 0.04
    #: rounds of smoothing of the completion over the surface's vertices (0: off): where two
    #: regions meet (an arm against the back) their colours blend over a few triangles instead
    #: of a jagged edge along the triangles
    fill_smooth: int = 3
    #: each band's colour from its well-seen texels: "mode" (the colour most of them share,
    #: :func:`avatar.stages.texture.dominant_colours`: a collar, a logo or a hand held in front
    #: of the body does not tint the band) or "trimmed_mean" (their mean without outliers)
    band_colour: str = "trimmed_mean"
    #: where the colours seen this share of a trunk band's half-width or more from its middle
    #: are another garment than the band's (not the same one shaded: the ratio test of
    #: :data:`avatar.stages.texture.SHADE_RATIO`), the band takes theirs: the sides say what
    #: the back is, the front's middle has an open jacket's shirt, a tie, a neckline; 0: off
    band_sides: float = 0.5
    #: the skin of the head where the photo does not show it well: "harmonic" (the colours
    #: it shows well carried smoothly over the rest of the head: the side of a face continues
    #: the cheek) or "median" (the face's median skin colour)
    head_skin: str = "harmonic"

    def __post_init__(self):
        if self.band_colour not in BAND_COLOURS:
            raise ConfigError(f"unknown texture band_colour {self.band_colour!r}: choose one "
                              f"of {', '.join(BAND_COLOURS)}")
        if self.head_skin not in HEAD_SKINS:
            raise ConfigError(f"unknown texture head_skin {self.head_skin!r}: choose one of "
                              f"{', '.join(HEAD_SKINS)}")
        if not 0.0 <= self.band_sides < 1.0:
            raise ConfigError(f"texture band_sides {self.band_sides!r}: give a share of the "
                              "band's half-width in [0, 1)")
        if self.back_fill not in BACK_FILLS:
            raise ConfigError(f"unknown texture back_fill {self.back_fill!r}: choose one of "
                              f"{', '.join(BACK_FILLS)}")
        for name in ("facing", "head_facing"):
            lo, hi = getattr(self, name)
            if not -1.0 <= lo < hi <= 1.0:
                raise ConfigError(f"texture {name} {getattr(self, name)!r}: give two normal "
                                  "components -1 <= low < high <= 1")
        if not 0.0 <= self.back_projection <= 1.0:
            raise ConfigError(f"texture back_projection {self.back_projection!r}: give a "
                              "share in [0, 1]")
        if not 0.0 < self.back_blur < 0.5:
            raise ConfigError(f"texture back_blur {self.back_blur!r}: give a share of the "
                              "person's height in (0, 0.5)")
        if self.fill_smooth < 0:
            raise ConfigError(f"texture fill_smooth {self.fill_smooth!r}: give a number of "
                              "rounds >= 0")
        if not 0.0 <= self.local_blur < 0.5:
            raise ConfigError(f"texture local_blur {self.local_blur!r}: give a share of the "
                              "person's height in [0, 0.5)")
        if self.local_reach is not None and not 0.0 < self.local_reach <= 2.0:
            raise ConfigError(f"texture local_reach {self.local_reach!r}: give a normal "
                              "component in (0, 2], or none")
        if not 0.0 < self.edge_fraction < 0.5:
            raise ConfigError(f"texture edge_fraction {self.edge_fraction!r}: give a share of "
                              "the person's height in (0, 0.5)")


@dataclass(frozen=True)
class RigConfig:
    """Skin weights of the exported surface (:func:`avatar.body.rig.limit_tears`)."""

    #: weights are relaxed along edges that a joint turned by 90 degrees could stretch past
    #: ``1 + tear_limit + 0.71`` times their length; None: the weights as carried over
    tear_limit: float | None = 2.0
    tear_rounds: int = 100  #: relaxation rounds at most

    def __post_init__(self):
        if self.tear_limit is not None and not self.tear_limit > 0:
            raise ConfigError(f"rig tear_limit {self.tear_limit!r}: give a number > 0, or none")
        if self.tear_rounds < 0:
            raise ConfigError(f"rig tear_rounds {self.tear_rounds!r}: give a count >= 0")


@dataclass(frozen=True)
class ExportConfig:
    """Output files."""

    formats: tuple[str, ...] = ("glb",)  #: any of glb, obj, ply
    jpeg_quality: int = 92
    #: write NAME.html beside NAME.glb: an offline report with a 3D viewer (:mod:`avatar.viewer`)
    html: bool = True


@dataclass(frozen=True)
class RenderConfig:
    """Verification renders."""

    size: int = 512  #: the longer side of side/back renders (pixels)
    enabled: bool = True  #: False: no renders and no silhouette check
    #: "check": the silhouette (rasterised, no OpenGL) and its overlay on the photo, enough for
    #: the silhouette IoU and the report; "all": also pyrender's textured and shaded front,
    #: side and back views and, with a face, the head from the front, at 3/4 and in profile
    level: str = "check"

    def __post_init__(self):
        if self.level not in ("check", "all"):
            raise ConfigError(f"unknown render level {self.level!r}: choose check or all")


@dataclass(frozen=True)
class BuildConfig:
    """Everything ``avatar build`` needs, one field per stage."""

    preset: str = "balanced"
    person: int | None = None  #: index of the person to reconstruct; None: the most prominent
    input: InputConfig = field(default_factory=InputConfig)
    detect: DetectConfig = field(default_factory=DetectConfig)
    plan: PlanConfig = field(default_factory=PlanConfig)
    fit: FitConfig = field(default_factory=FitConfig)
    body_network: BodyNetConfig = field(default_factory=BodyNetConfig)
    face: FaceConfig = field(default_factory=FaceConfig)
    hair: HairConfig = field(default_factory=HairConfig)
    texture: TextureConfig = field(default_factory=TextureConfig)
    rig: RigConfig = field(default_factory=RigConfig)
    export: ExportConfig = field(default_factory=ExportConfig)
    render: RenderConfig = field(default_factory=RenderConfig)

    def to_dict(self) -> dict:
        """The resolved configuration as plain JSON-ready data."""
        return dataclasses.asdict(self)


PRESETS: dict[str, BuildConfig] = {
    "fast": BuildConfig(
        preset="fast",
        fit=FitConfig(iterations_camera=25, iterations_full=50, silhouette_samples=500,
                      vertex_samples=1500),
        body_network=BodyNetConfig(resolution=128, coarse=32, max_faces=15_000, smooth_cells=0.75,
                                   min_voxel_m=0.010),
        texture=TextureConfig(size=512),
        render=RenderConfig(size=384),
    ),
    "balanced": BuildConfig(preset="balanced"),
    "high": BuildConfig(
        preset="high",
        fit=FitConfig(iterations_camera=60, iterations_full=250, silhouette_size=256,
                      silhouette_samples=1500, vertex_samples=5000),
        body_network=BodyNetConfig(resolution=512, coarse=64, max_faces=60_000, smooth_cells=3.0,
                                   min_voxel_m=0.0025),
        texture=TextureConfig(size=2048),
        render=RenderConfig(size=768),
    ),
}


def preset(name: str, **overrides) -> BuildConfig:
    """Return the named preset with top-level fields replaced.

    Args:
        name: one of :data:`PRESETS`.
        **overrides: top-level :class:`BuildConfig` fields (for example ``person=1`` or
            ``export=ExportConfig(formats=("glb", "obj"))``).

    Raises:
        ConfigError: unknown preset or field.
    """
    if name not in PRESETS:
        raise ConfigError(f"unknown preset {name!r}: choose one of {', '.join(PRESETS)}")
    names = {f.name for f in dataclasses.fields(BuildConfig)}
    unknown = set(overrides) - names
    if unknown:
        raise ConfigError(f"unknown config field(s) {sorted(unknown)}: known are {sorted(names)}")
    return dataclasses.replace(PRESETS[name], **overrides)


def with_settings(config: BuildConfig, settings) -> BuildConfig:
    """``config`` with ``SECTION.FIELD=VALUE`` settings applied (ablations, evaluations).

    Values are read as the field's type (``bool``: true/false/1/0; numbers; strings); ``none``
    turns an optional field off (``fit.lift_network=none``).

    Raises:
        ConfigError: a setting not of that form, an unknown section or field, or a value that
            does not parse as the field's type.
    """
    for setting in settings:
        key, sep, text = str(setting).partition("=")
        section, dot, name = key.strip().partition(".")
        if not sep or not dot:
            raise ConfigError(f"setting {setting!r} is not SECTION.FIELD=VALUE "
                              "(e.g. body_network.smooth_cells=1.0)")
        sub = getattr(config, section, None)
        if not dataclasses.is_dataclass(sub):
            raise ConfigError(f"setting {setting!r}: no config section {section!r}")
        fields = {f.name: f for f in dataclasses.fields(sub)}
        if name not in fields:
            raise ConfigError(f"setting {setting!r}: {section} has no field {name!r}; known are "
                              f"{sorted(fields)}")
        current = getattr(sub, name)
        text = text.strip()
        optional = "None" in str(fields[name].type)
        try:
            if optional and text.lower() == "none":
                value = None
            elif current is None:  # an optional field that is off: the annotation's type
                kind = str(fields[name].type)
                value = float(text) if "float" in kind else int(text) if "int" in kind else text
            elif isinstance(current, bool):
                if text.lower() not in ("true", "false", "1", "0"):
                    raise ValueError(text)
                value = text.lower() in ("true", "1")
            elif isinstance(current, (int, float)):
                value = type(current)(float(text) if isinstance(current, float) else int(text))
            else:
                value = text
        except ValueError as exc:
            raise ConfigError(f"setting {setting!r}: {text!r} is not a "
                              f"{type(current).__name__}") from exc
        config = dataclasses.replace(config, **{section: dataclasses.replace(sub, **{name: value})})
    return config


def config_from_dict(data: dict) -> BuildConfig:
    """Rebuild a :class:`BuildConfig` from :meth:`BuildConfig.to_dict` output."""
    kinds = {f.name: f.type for f in dataclasses.fields(BuildConfig)}
    nested = {}
    for name, value in data.items():
        if isinstance(value, dict):
            cls = globals()[kinds[name]]
            nested[name] = cls(**{k: tuple(v) if isinstance(v, list) else v
                                  for k, v in value.items()})
        else:
            nested[name] = value
    return BuildConfig(**nested)
