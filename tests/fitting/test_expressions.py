"""Expressions: the template's FACS shapes carried to the fitted head through the fit's own Jacobian."""

from __future__ import annotations

import numpy as np
import pytest

from facerecon.fitting.expressions import (
    PRESETS,
    BoneGuard,
    ExpressionError,
    Hinge,
    Poser,
    carry,
    jacobians,
    parse_weights,
    shipped_expressions,
)
from facerecon.fitting.hints import load_guides
from facerecon.fitting.landmarks import read_markups
from facerecon.fitting.reconstruct import ReconstructOptions, SkullContext, fitted_map, reconstruct
from facerecon.fitting.tables import load_table
from facerecon.fitting.warp import ThinPlateWarp
from facerecon.resources import resource_path
from facerecon.volume.io import load_volume
from facerecon.volume.surfaces import extract_surfaces

SAMPLE = resource_path("samples", "vhf")


@pytest.fixture(scope="module")
def expressions(template):
    return shipped_expressions(len(template.mesh.vertices))


@pytest.fixture(scope="module")
def sample_ct():
    """The sample's CT and its surfaces, extracted once for the module."""
    volume = load_volume(SAMPLE / "vhf_head_1mm.mha")
    return volume, extract_surfaces(volume)


@pytest.fixture(scope="module")
def fitted(template, sample_ct):
    """The sample fitted with its reference landmarks and guides, and the fit's map."""
    volume, surfaces = sample_ct
    ctx = SkullContext(surfaces.skull, volume=volume, bone_level=surfaces.thresholds.bone)
    result = reconstruct(ctx, read_markups(SAMPLE / "skull_landmarks.mrk.json"), template, load_table("rhine1984"),
                         ReconstructOptions(), load_guides(SAMPLE / "guides.json"))  # fmt: skip
    return result, *fitted_map(result)


def _posed(fitted, expressions, name: str) -> np.ndarray:
    result, warp, linear = fitted
    moved = carry(warp, linear, result.aligned_template.vertices,
                  expressions.displacement(expressions.shape_weights(name)), result.mesh.faces)  # fmt: skip
    return result.mesh.vertices + moved


def _nearest(template, name: str) -> int:
    return int(np.argmin(np.linalg.norm(template.mesh.vertices - template.landmarks[name], axis=1)))


def test_the_shapes_are_the_model_s_with_its_facs_table(template, expressions):
    assert expressions.shapes.shape == (55, len(template.mesh.vertices), 3)
    assert expressions.info["template_version"] == template.version
    assert expressions.facs["AU12"] == ["mouthSmile_L", "mouthSmile_R"] and expressions.facs["AU27"] == ["jawOpen"]
    assert expressions.facs["AU30L"] == ["jawLeft"]  # one AU per side, not both sides cancelling
    # Every preset's action units are in the model (AU23 is not: anger takes AU24, and says so).
    for preset in PRESETS:
        assert expressions.shape_weights(preset) or preset == "neutral"


def test_zero_weights_are_the_identity(fitted, expressions):
    result, warp, linear = fitted
    assert expressions.shape_weights("neutral") == {}
    assert expressions.shape_weights(au={"AU12": 0.0}) == {}
    moved = carry(warp, linear, result.aligned_template.vertices, expressions.displacement({}))
    assert np.array_equal(moved, np.zeros_like(moved))


def test_under_an_affine_fit_the_carried_shape_is_the_affinely_mapped_one(template):
    """Deformation transfer: with a warp that is affine (its pairs an affine image of each other), every vertex's
    Jacobian is that affine map, so a shape comes out mapped by it and the similarity exactly (also after the
    Jacobians are averaged over the mesh: a constant stays constant)."""
    rng = np.random.default_rng(4)
    source = rng.normal(0.0, 60.0, (40, 3))
    a = np.eye(3) + rng.normal(0.0, 0.2, (3, 3))
    warp = ThinPlateWarp(source, source @ a.T + np.array([5.0, -3.0, 200.0]))
    linear = 1.1 * np.linalg.qr(rng.normal(size=(3, 3)))[0]
    points = template.mesh.vertices
    shape = rng.normal(0.0, 5.0, points.shape)
    for faces in (None, template.mesh.faces):
        np.testing.assert_allclose(carry(warp, linear, points, shape, faces), shape @ (a @ linear).T, atol=1e-8)
    # A warp that bends does not carry a shape affinely: the test can tell.
    bent = ThinPlateWarp(source, source @ a.T + rng.normal(0.0, 3.0, source.shape))
    assert np.abs(carry(bent, linear, points, shape) - shape @ (a @ linear).T).max() > 0.1


def test_a_smile_moves_both_mouth_corners_and_leaves_the_forehead(poser_parts, expressions, template):
    result = poser_parts[0]
    poser = _poser(poser_parts, expressions, template, guard=False)

    def moved(name):
        return np.linalg.norm(poser.pose(expressions.shape_weights(name)).vertices - result.mesh.vertices, axis=1)

    smile = moved("smile")
    # The template's mouth corners (the ch skin landmarks): the model's smile pulls each by ~10 mm.
    corners = [smile[_nearest(template, n)] for n in ("ch_L", "ch_R")]
    assert min(corners) >= 3.0, corners
    # Forehead: the face region from 15 mm above the eyebrows up (template frame, S up); at most 0.5 mm (median).
    # The model's own AU6 shape (cheekSquint, as upstream's FACS table has it) slides the whole forehead skin down
    # and back by 0.75 mm on the template itself (the carried smile: 0.67 mm on this head); the poser leaves the
    # forehead to its own muscles' shapes. Measured: 0.0 mm. The brows' AUs still move it (worried, AU1 + AU4:
    # 2.47 mm), and AU6 alone still raises the cheeks (7.2 mm at most).
    z = template.mesh.vertices[:, 2]
    brows = template.region_mask("eyebrows")
    forehead = template.region_mask("face") & (z > z[brows].max() + 15.0)
    own = np.linalg.norm(expressions.displacement(expressions.shape_weights("smile")), axis=1)
    assert forehead.sum() > 50 and np.median(own[forehead]) > 0.5  # the capture's slide is there to leave out
    cheeks = np.linalg.norm(poser.pose(expressions.shape_weights(au={"AU6": 1.0})).vertices - result.mesh.vertices,
                            axis=1)  # fmt: skip
    assert np.median(smile[forehead]) <= 0.5
    assert np.median(moved("worried")[forehead]) > 1.0 and cheeks.max() > 3.0


def test_surprise_drops_the_chin_and_keeps_the_vertex_order(fitted, expressions, template):
    result, _, _ = fitted
    posed = _posed(fitted, expressions, "surprise")
    assert posed.shape == result.mesh.vertices.shape
    # Inferior in this CT is -S: the head's own superior axis is the head frame's; the chin's skin point
    # (the template's pog) goes down by the jaw drop (AU27 at 0.4: ~10 mm on this head).
    superior = np.asarray(result.extra["head_frame"]["superior"])
    chin = _nearest(template, "pog")
    drop = float((result.mesh.vertices[chin] - posed[chin]) @ superior)
    assert drop >= 4.0, drop


def test_bad_expressions_are_one_clear_error(expressions):
    with pytest.raises(ExpressionError, match="unknown expression 'grin'; the presets are neutral, smile"):
        expressions.shape_weights("grin")
    with pytest.raises(ExpressionError, match="unknown action unit 'AU23'"):
        expressions.shape_weights(au={"AU23": 1.0})
    with pytest.raises(ExpressionError, match="unknown expression shape 'mouthSmile'"):
        expressions.shape_weights(shapes={"mouthSmile": 1.0})
    with pytest.raises(ExpressionError, match=r"weights must lie in \[-1.5, 1.5\]"):
        expressions.shape_weights(au={"AU12": 3.0})
    with pytest.raises(ExpressionError, match="--expression-au: expected NAME=WEIGHT"):
        parse_weights("AU12", "--expression-au")
    assert parse_weights(" AU12=0.8, AU6=0.5 ", "x") == {"AU12": 0.8, "AU6": 0.5}


@pytest.fixture(scope="module")
def poser_parts(fitted, sample_ct):
    """The sample's skull registered to the reference (its condyles, its mandible's triangles) and the CT."""
    from facerecon.fitting.autolandmarks import register_atlas
    from facerecon.fitting.skull_atlas import load_atlas
    from facerecon.fitting.skull_parts import condyles, mandible_faces

    result, warp, linear = fitted
    volume, surfaces = sample_ct
    atlas = load_atlas()
    reg = register_atlas(atlas, surfaces.skull)
    hinge = Hinge.through(*condyles(atlas, reg), "test")
    maps = jacobians(warp, linear, result.aligned_template.vertices, result.mesh.faces)
    guard = BoneGuard(surfaces.skull, mandible_faces(surfaces.skull, atlas, reg), hinge, volume=volume,
                      bone_level=surfaces.thresholds.bone)  # fmt: skip
    return result, maps, hinge, guard


def _poser(poser_parts, expressions, template, hinge="ct", guard=True) -> Poser:
    result, maps, ct_hinge, bone = poser_parts
    return Poser(result.mesh, maps, expressions, template.region, template.region_names, template.mesh.vertices,
                 ct_hinge if hinge == "ct" else hinge, bone if guard else None)  # fmt: skip


def test_the_jaw_opens_about_this_skull_s_condyles(poser_parts, expressions, template):
    """The condyles found through the registration are the sample's (about 10 cm apart, behind and above the
    chin); surprise's jaw drop turns the chin about them: at least 4 mm of arc, and the turn, not the template's
    own path, decides where the chin goes (a hinge 3 cm lower sends it elsewhere)."""
    result, _, hinge, _ = poser_parts
    head = result.mesh.vertices
    chin = _nearest(template, "pog")
    frame = {k: np.asarray(v) for k, v in result.extra["head_frame"].items()}
    assert abs(hinge.axis @ frame["left"]) > 0.95  # the axis runs left-right
    # The chin skin lies ~9 cm in front of the condyles and ~6 cm below them on this head (measured 92 / 60 mm).
    assert (head[chin] - hinge.centre) @ frame["anterior"] > 60 and (hinge.centre - head[chin]) @ frame["superior"] > 40
    poser = _poser(poser_parts, expressions, template, guard=False)
    posed = poser.pose(expressions.shape_weights("surprise"))
    angle = np.radians(posed.info["jaw"]["angle_deg"])
    share = poser.jaw["share"][chin]
    r = head[chin] - hinge.centre
    rho = np.linalg.norm(r - (r @ hinge.axis) * hinge.axis)
    assert share > 0.9 and abs(angle) * share * rho >= 4.0, (angle, share, rho)
    # The chin rides on the circle about the hinge, but for the share of the capture's glide it keeps where it
    # follows the jaw less than fully (1 - share) and for the brows' and lids' shapes in surprise (hundredths of a
    # millimetre there).
    turned = hinge.rotate(head[chin][None], share * angle)[0]
    glide = 0.4 * (1.0 - share) * np.linalg.norm(poser.jaw["rest"][chin])
    assert np.linalg.norm(posed.vertices[chin] - turned) < glide + 0.05
    lower = Hinge(hinge.centre - 30.0 * frame["superior"], hinge.axis, "30 mm lower")
    other = _poser(poser_parts, expressions, template, hinge=lower, guard=False).pose(
        expressions.shape_weights("surprise"))
    assert np.linalg.norm(other.vertices[chin] - posed.vertices[chin]) > 2.0


def test_the_neck_and_the_back_of_the_head_stay_put(poser_parts, expressions, template):
    poser = _poser(poser_parts, expressions, template, guard=False)
    far = poser.still == 0.0
    for name in PRESETS:
        moved = np.linalg.norm(poser.pose(expressions.shape_weights(name)).vertices - poser.head.vertices, axis=1)
        assert np.all(moved[far] == 0.0), name
        # The neck and the scalp: measured medians 0.00 / <= 0.01 mm. (The ears, 1-2 cm from the face region's
        # edge, keep part of the captures' own ~1 mm: smile 0.56 mm.)
        for region in ("neck", "scalp"):
            assert np.median(moved[template.region_mask(region)]) < 0.05, (name, region)
    # The face itself is not faded: the still weight is 1 on every region that makes expressions.
    assert np.all(poser.still[template.region_mask("lips", "eyebrows", "eyelids", "nose")] == 1.0)


def test_no_skin_enters_the_bone_in_any_preset(poser_parts, expressions, template):
    """With the skull (the mandible turned with the jaw), every preset's skin ends outside the bone; what was
    pushed out is recorded. Motion driving skin deeper than a push can mend is held back (a capture's mouth corner
    driven through the teeth: pushing it out along the bone turns the lips' triangles; see the next test). On the
    sample every preset ends with no vertex in the bone (measured; the smile kept 4 at 0.13 mm, pulled back in by
    their neighbours' spread, before what the rounds leave was pushed out on its own)."""
    poser = _poser(poser_parts, expressions, template)
    for name in PRESETS:
        posed = poser.pose(expressions.shape_weights(name))
        bone = posed.info["bone"]
        assert bone["vertices_inside_bone"] == 0, (name, bone)
        cleared = bone["before_clearance"]["vertices_inside_bone"] - bone["vertices_inside_bone"]
        assert bone["vertices_pushed"] >= cleared, bone
        # The bone moves the skin no more than it needs: no vertex ends over 4 mm from where the expression put
        # it (measured at most 2.6 mm here, the smile; 4.4 mm on `facerecon reconstruct`'s fit, its upper lip's
        # inner side held back by a quarter of its 8.5 mm and pushed out 2 mm; holding a vertex back by half its
        # motion a round had held the middle of disgust's raised upper lip 10 mm below its neighbours, a spike).
        free = poser.pose(expressions.shape_weights(name), clear_bone=False).vertices
        assert np.linalg.norm(posed.vertices - free, axis=1).max() < 4.0, name
    # The guard's own test: a point pushed 5 mm into the vault is inside, 5 mm out of it is outside.
    _, _, _, guard = poser_parts
    vertex = _nearest(template, "g")
    n = guard.signed(poser.head.vertices[vertex][None], normals_within_mm=50.0)[1][0]
    skull_g = guard.parts["cranium"].vertices[np.argmin(np.linalg.norm(guard.parts["cranium"].vertices
                                                                         - poser.head.vertices[vertex], axis=1))]
    s, _ = guard.signed(np.array([skull_g - 3.0 * n, skull_g + 5.0 * n]))
    assert s[0] < 0 < s[1], s


def test_a_carried_smile_does_not_tear_the_lips(poser_parts, expressions, template):
    """The fit's Jacobians vary across the lips (the warp bends where the targets crowd over the teeth); carried
    by Jacobians averaged over too small a neighbourhood the smile tore the sample's lips: 374 triangles turned by
    more than 60° against the neutral head (averaged over ~4 mm), where the capture itself turns 26 on the
    template. Over ~2 cm (JACOBIAN_SMOOTHING) it turns fewer than 150 (measured 87 here, 114 on `facerecon
    reconstruct`'s fit) and the mouth corners still move their ~19 mm."""
    from facerecon.fitting.reconstruct import folded
    from facerecon.volume.mesh import Mesh

    poser = _poser(poser_parts, expressions, template)
    neutral = Mesh(poser.pose({}).vertices, poser.head.faces)
    smile = Mesh(poser.pose(expressions.shape_weights("smile")).vertices, poser.head.faces)
    assert folded(neutral, smile).sum() < 150
    corners = [_nearest(template, n) for n in ("ch_L", "ch_R")]
    assert (np.linalg.norm(smile.vertices[corners] - neutral.vertices[corners], axis=1) > 15.0).all()


def test_dense_ct_off_the_skull_is_not_its_bone():
    """The guard's inside test is the CT's near the skull's surface, but CT as dense as bone more than
    PUSH_DEPTH_MM outside the skull's surface is not the skull's bone (rt-head-chus082's bite block between the
    teeth, ~450 HU 5-7 mm off the maxilla, had held its smile's upper lip back at 44 vertices): a point there
    is outside; a point as deep inside the skull is inside, and the CT decides within PUSH_DEPTH_MM of it."""
    from facerecon.fitting.expressions import PUSH_DEPTH_MM
    from facerecon.volume.model import Volume
    from facerecon.volume.surfaces import isosurface, orient_outward

    # A ball of bone of radius 30 mm, and a dense lump 5 mm outside it (not part of the skull's surface).
    z, y, x = np.mgrid[-50:51, -50:51, -50:51].astype(float)
    hu = np.where(x**2 + y**2 + z**2 <= 30.0**2, 1000.0, -100.0)
    lump = (x - 35.0) ** 2 + y**2 + z**2 <= 3.0**2
    volume = Volume(np.where(lump, 1000.0, hu).astype(np.float32), spacing=(1.0, 1.0, 1.0),
                    origin=(-50.0, -50.0, -50.0))  # fmt: skip
    ball = Volume(hu.astype(np.float32), spacing=(1.0, 1.0, 1.0), origin=(-50.0, -50.0, -50.0))
    skull = orient_outward(isosurface(ball, 400.0), ball)
    guard = BoneGuard(skull, np.zeros(len(skull.faces), bool), None, volume=volume, bone_level=400.0)
    s, _ = guard.signed(np.array([[35.0, 0.0, 0.0], [25.0, 0.0, 0.0], [31.0, 0.0, 0.0], [29.0, 0.0, 0.0]]))
    # The ball's surface lies at ~30.5 mm (the 400 HU level between its last voxel and the next).
    assert s[0] > PUSH_DEPTH_MM  # in the lump, ~4.5 mm off the surface: outside
    assert s[1] < -PUSH_DEPTH_MM  # as deep inside the ball: inside
    assert s[2] > 0 > s[3]


def test_motion_the_bone_stops_is_held_back(poser_parts, expressions, template):
    """A smile at three times its weight drives the upper lip's inner side deeper into the maxilla than a push can
    mend (over PUSH_DEPTH_MM); that motion is held back where the bone stops it, so no vertex ends inside, while
    the mouth corners still travel most of their way and the rest of the face is untouched by the holding."""
    poser = _poser(poser_parts, expressions, template)
    weights = {k: 3.0 * w for k, w in expressions.shape_weights("smile").items()}
    free = poser.pose(weights, clear_bone=False).vertices
    posed = poser.pose(weights)
    bone = posed.info["bone"]
    assert bone["held_back"]["vertices"] > 0 and bone["held_back"]["least_share_kept"] < 1.0, bone
    assert bone["vertices_inside_bone"] == 0, bone
    head = poser.head.vertices
    for name in ("ch_L", "ch_R"):
        corner = _nearest(template, name)
        assert np.linalg.norm(posed.vertices[corner] - head[corner]) > 0.5 * np.linalg.norm(free[corner] - head[corner])
    forehead = template.mesh.vertices[:, 2] > template.landmarks["g"][2] + 20.0  # 2 cm above glabella and up
    assert np.abs(posed.vertices[forehead] - free[forehead]).max() < 0.01


def test_the_lids_rest_on_the_eyeballs(fitted, template):
    """On the sample's fitted head with a globe where its left eye would be: the lid skin in front of it within
    half of LID_REACH_MM comes to LID_MM off it, none is left inside, the skin near follows less and the far skin
    (the back of the head) not at all."""
    from facerecon.fitting.expressions import LID_MM, LID_REACH_MM, Globe, _one_ring_mean, rest_lids

    result, _, _ = fitted
    head = result.mesh
    lids = template.region_mask("eyelids")
    frame = {k: np.asarray(v) for k, v in result.extra["head_frame"].items()}
    left = lids & ((head.vertices - head.vertices[lids].mean(0)) @ frame["left"] > 0)
    centre = head.vertices[left].mean(0) - 10.0 * frame["anterior"]  # lids ~1-2 mm in front of a 12 mm globe
    globe = Globe(centre, 12.0, frame["anterior"])
    mean = _one_ring_mean(head.faces, len(head.vertices))
    before = np.linalg.norm(head.vertices - centre, axis=1) - globe.radius
    out, info = rest_lids(head.vertices, lids, [globe], mean)
    after = np.linalg.norm(out - centre, axis=1) - globe.radius
    front = ((head.vertices - centre) @ frame["anterior"]) > 0
    set_ = (lids & front & (before < 0.5 * LID_REACH_MM)) | (before < 0.5 * LID_MM)
    assert info["inside_before"] > 0 and set_.sum() > 20
    np.testing.assert_allclose(after[set_], LID_MM, atol=1e-9)
    assert after.min() > 0.0  # no skin inside the eyeball (the skin following the lids may come nearer than LID_MM)
    scalp = template.region_mask("scalp")
    assert np.array_equal(out[scalp], head.vertices[scalp])


def test_the_eye_openings_show_the_eye_and_its_socket_not_the_inside_of_the_head(fitted, template):
    """Looking straight at each eye of the sample's fitted head (its lids resting on the eyes placed in its
    orbits; rays 0.5 mm apart through the opening between the lids): without the sockets 7.6 % (left) and 7.2 %
    (right) of them see the inside of the head at the corners, where the opening is wider than the globe; with
    them 0.5 % and none, and those within 1.3 mm of the left lower lid's edge, whose inner side the lids' resting
    on the globe turns towards the viewer. The sockets' rims are the lid edges themselves."""
    from facerecon.fitting.expressions import Globe, _one_ring_mean, rest_lids
    from facerecon.fitting.eyes import lid_edges, place_eyes, with_sockets
    from facerecon.fitting.geometry import RayCaster
    from facerecon.volume.mesh import Mesh

    result, _, _ = fitted
    frame = {k: np.asarray(v) for k, v in result.extra["head_frame"].items()}
    eyes, _ = place_eyes(result.skull_landmarks, frame["left"], frame["anterior"], frame["superior"])
    lids = template.region_mask("eyelids")
    globes = [Globe(e.centre, 12.0, (e.apex - e.centre) / np.linalg.norm(e.apex - e.centre)) for e in eyes]
    head = Mesh(rest_lids(result.mesh.vertices, lids, globes, _one_ring_mean(result.mesh.faces,
                                                                            len(result.mesh.vertices)))[0],
                result.mesh.faces)  # fmt: skip
    edges = lid_edges(head.faces, lids)
    assert len(edges) == 2
    socketed = with_sockets(eyes, head.vertices, edges, frame["left"])
    for bare, eye in zip(eyes, socketed, strict=True):
        edge = min(edges, key=lambda e: float(np.linalg.norm(head.vertices[e].mean(0) - eye.centre)))
        # The socket's open boundary is the lid edge: no gap between the lids and the socket.
        rim = eye.mesh.vertices[len(bare.mesh.vertices):][: len(edge)]
        np.testing.assert_array_equal(rim, head.vertices[edge])
        gaze = globes[eyes.index(bare)].gaze
        u = np.cross(frame["superior"], gaze)
        u /= np.linalg.norm(u)
        v = np.cross(gaze, u)
        ring = np.column_stack([(head.vertices[edge] - eye.centre) @ u, (head.vertices[edge] - eye.centre) @ v])
        grid = np.stack(np.meshgrid(np.arange(-25.0, 25.0, 0.5), np.arange(-15.0, 15.0, 0.5)), -1).reshape(-1, 2)
        inside = _in_polygon(grid, ring)
        origins = eye.centre + 60.0 * gaze + grid[inside, :1] * u + grid[inside, 1:] * v
        ahead = np.tile(-gaze, (len(origins), 1))
        seen_head = RayCaster(head).first_hit(origins, ahead)
        for mesh, expect_hole in ((bare.mesh, True), (eye.mesh, False)):
            seen_eye = RayCaster(mesh).first_hit(origins, ahead)
            head_first = seen_head.hit & (~seen_eye.hit | (seen_head.distance < seen_eye.distance))
            # The inside of the head: the back of one of its triangles (the head's normals point out).
            back = head.face_normals()[np.maximum(seen_head.triangle, 0)] @ -gaze > 0
            hole = head_first & back
            # How far inside the opening (its outline seen from the front) each such ray passes.
            a, b = ring, np.roll(ring, -1, axis=0)
            q = grid[inside][hole]
            t = np.clip(np.einsum("kij,ij->ki", q[:, None] - a, b - a) / np.einsum("ij,ij->i", b - a, b - a), 0, 1)
            rim = np.linalg.norm(a + t[..., None] * (b - a) - q[:, None], axis=2).min(1) if len(q) else np.zeros(0)
            if expect_hole:
                assert hole.mean() > 0.05, (eye.side, hole.mean())
            else:
                assert hole.mean() < 0.01 and (rim < 1.5).all(), (eye.side, hole.mean(), rim)


@pytest.mark.parametrize("name", ["surprise", "disgust"])
def test_an_open_mouth_shows_its_inside_not_the_inside_of_the_head(poser_parts, expressions, template, name):
    """With the lips apart (surprise's jaw drop, disgust's raised upper lip) on the sample's fitted head, looking
    straight at the mouth (rays 0.5 mm apart through the outline of the lips' inner edge, seen from the front):
    without the mouth's inside 48 % / 55 % of them see the inside of the back of the head (the rest meet the
    lips' front, which overhangs the edge); with it none. The cavity starts on the lips' edge (no gap), is seen
    only through that outline, and lies inside the head with its openings closed (nothing of it shows through
    the cheeks or the chin)."""
    import trimesh

    from facerecon.fitting.geometry import RayCaster, open_loops
    from facerecon.fitting.mouth import MOUTH_RINGS, cavity, mouth_edge
    from facerecon.volume.mesh import Mesh

    result = poser_parts[0]
    frame = {k: np.asarray(v) for k, v in result.extra["head_frame"].items()}
    head = Mesh(_poser(poser_parts, expressions, template, guard=False).pose(expressions.shape_weights(name)).vertices,
                result.mesh.faces)  # fmt: skip
    edge = mouth_edge(head.faces, template.region_mask("lips"))
    assert edge is not None and len(edge) > 40
    inside, rgb = cavity(head.vertices[edge], frame["anterior"], (0.7, 0.3, 0.3))
    np.testing.assert_array_equal(inside.vertices[: len(edge)], head.vertices[edge])
    assert rgb[len(edge) * (MOUTH_RINGS // 2 + 1):].max() < 40  # dark towards the throat
    a, u, v = frame["anterior"], frame["left"], frame["superior"]
    centre = head.vertices[edge].mean(0)
    ring = np.column_stack([(head.vertices[edge] - centre) @ u, (head.vertices[edge] - centre) @ v])
    grid = np.stack(np.meshgrid(np.arange(-30.0, 30.0, 0.5), np.arange(-25.0, 25.0, 0.5)), -1).reshape(-1, 2)
    through = _in_polygon(grid, ring)
    assert through.sum() > 100, through.sum()  # the lips stand apart: at least 25 mm² of opening
    origins = centre + 80.0 * a + grid[:, :1] * u + grid[:, 1:] * v
    ahead = np.tile(-a, (len(origins), 1))
    seen_head = RayCaster(head).first_hit(origins, ahead)
    seen_mouth = RayCaster(inside).first_hit(origins, ahead)
    back = head.face_normals()[np.maximum(seen_head.triangle, 0)] @ -a > 0  # the back of a skin triangle
    head_first = seen_head.hit & (~seen_mouth.hit | (seen_head.distance < seen_mouth.distance))
    assert (seen_head.hit & back)[through].mean() > 0.25  # without the mouth (measured 0.48, 0.55)
    assert not (head_first & back)[through].any()
    # Nothing of the cavity is seen from the front but through the opening.
    assert not (seen_mouth.hit & ~head_first & ~through).any()
    # The cavity behind the first ring lies in the head closed over its openings (the neck, the eyes, the mouth).
    closed = [head.faces]
    vertices = [head.vertices]
    for loop in open_loops(head.faces, np.ones(len(head.vertices))):
        n = sum(len(x) for x in vertices)
        vertices.append(head.vertices[loop].mean(0)[None])
        closed.append(np.column_stack([loop, np.roll(loop, -1), np.full(len(loop), n)]))
    shut = trimesh.Trimesh(np.vstack(vertices), np.vstack(closed), process=False)
    assert shut.contains(inside.vertices[2 * len(edge):]).all()


def _in_polygon(points: np.ndarray, ring: np.ndarray) -> np.ndarray:
    """Even-odd rule: which 2-D `points` lie inside the closed polygon `ring` (K, 2)."""
    x, y = points[:, :1], points[:, 1:]
    a, b = ring, np.roll(ring, -1, axis=0)
    crosses = ((a[:, 1] > y) != (b[:, 1] > y)) & (
        x < a[:, 0] + (y - a[:, 1]) * (b[:, 0] - a[:, 0]) / np.where(b[:, 1] == a[:, 1], 1e-12, b[:, 1] - a[:, 1]))
    return crosses.sum(1) % 2 == 1
