"""A stage's own camera (scenes/usd.py role "camera", scenes/camera.py): read in any units and up axis, checked
against USD's own projection, written back by scenes.write_stage, and refused with the reason."""

from __future__ import annotations


import numpy as np
import pytest
from _helpers import tilted_camera

from hemosuction.scenes import CameraSpec, SceneError, default_camera, load, resolve, scene_camera
from hemosuction.scenes.author import builtin_description, write_stage


@pytest.fixture(scope="module")
def case1():
    return resolve("case1")


def _stage_with(tmp_path, edit, *, meters_per_unit=0.01, up_axis="Y", name="cam.usda"):
    """case1 written as a stage, then ``edit(stage)`` (pxr), saved."""
    from pxr import Usd

    path = write_stage(builtin_description("case1", with_solid=True), tmp_path / name,
                       meters_per_unit=meters_per_unit, up_axis=up_axis)
    stage = Usd.Stage.Open(str(path))
    edit(stage)
    stage.GetRootLayer().Save()
    return path


def _define(stage, path="/Cavity/Endoscope", role=True):
    from pxr import Sdf, UsdGeom

    camera = UsdGeom.Camera.Define(stage, path)
    if role:
        camera.GetPrim().CreateAttribute("hemosuction:role", Sdf.ValueTypeNames.String, custom=True).Set("camera")
    return camera


def _looking_down(stage, height: float, resolution: str = "hemosuction:camera:resolution"):
    """A camera over case1's middle at ``height`` (stage units), looking straight down, 64 × 48 pixels given as the
    attribute ``resolution`` (a misspelt name: a typo's)."""
    from pxr import Gf, Sdf, UsdGeom

    camera = _define(stage)
    xf = UsdGeom.Xformable(camera.GetPrim())
    xf.AddTranslateOp().Set(Gf.Vec3d(5.0, height, 4.1))
    xf.AddRotateXOp().Set(-90.0)
    camera.GetPrim().CreateAttribute(resolution, Sdf.ValueTypeNames.Int2, custom=True).Set(Gf.Vec2i(64, 48))


@pytest.mark.parametrize("meters_per_unit, up_axis", [(0.01, "Y"), (1.0, "Z"), (0.001, "Z")])
def test_a_written_camera_reads_back_in_any_units_and_up_axis(case1, tmp_path, meters_per_unit, up_axis):
    description = builtin_description("case1", with_solid=True)
    camera = tilted_camera(case1, 20.0)
    description.camera = CameraSpec.from_camera(camera)
    scene = load(write_stage(description, tmp_path / "c.usda", meters_per_unit=meters_per_unit, up_axis=up_axis))
    got = scene.camera
    assert (got.width, got.height) == (camera.width, camera.height)
    np.testing.assert_allclose(got.pose, camera.pose, atol=1e-9 * max(1.0, 1 / meters_per_unit))
    assert got.fx == pytest.approx(camera.fx, rel=1e-6) and got.fy == pytest.approx(camera.fy, rel=1e-6)
    assert scene_camera(scene) is got


def test_a_dcc_camera_projects_as_usd_itself_projects(tmp_path):
    """A camera authored as a DCC tool would (translate, rotate, USD's default apertures, no resolution) in a Z-up
    stage in metres: every corner of the domain lands on the pixel that USD's own view and projection matrices
    (Gf.Frustum) give, so the pose conversion, the −z look direction and the field of view agree with USD."""
    from pxr import Gf, Usd, UsdGeom

    def edit(stage):
        camera = _define(stage)
        xf = UsdGeom.Xformable(camera.GetPrim())
        xf.AddTranslateOp().Set(Gf.Vec3d(0.06, -0.03, 0.45))  # stage units (m), Z up: 40 cm above the top, off-centre
        xf.AddRotateXYZOp().Set(Gf.Vec3f(3.0, -2.0, 15.0))   # looking down (Z-up's default camera looks along −z)

    path = _stage_with(tmp_path, edit, meters_per_unit=1.0, up_axis="Z")
    scene = load(path)
    cam = scene.camera
    assert cam is not None and cam.width >= 8
    stage = Usd.Stage.Open(str(path))
    usd_camera = UsdGeom.Camera(stage.GetPrimAtPath("/Cavity/Endoscope")).GetCamera(Usd.TimeCode.EarliestTime())
    frustum = usd_camera.frustum
    view, projection = frustum.ComputeViewMatrix(), frustum.ComputeProjectionMatrix()
    lo, hi = scene.domain_min, scene.domain_max
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    for p in corners:
        stage_point = Gf.Vec3d(p[0] / 100.0, -p[2] / 100.0, p[1] / 100.0)  # cm Y-up -> m Z-up
        ndc = projection.Transform(view.Transform(stage_point))
        # NDC ±1 at the apertures' edges; square pixels, the horizontal aperture across the width; image y down.
        tan_x = usd_camera.horizontalAperture / (2 * usd_camera.focalLength)
        tan_y = usd_camera.verticalAperture / (2 * usd_camera.focalLength)
        expected_u = (ndc[0] + 1.0) / 2.0 * cam.width - 0.5
        expected_v = cam.cy - ndc[1] * tan_y * cam.width / (2 * tan_x)
        u, v = cam.project(p)
        assert (u, v) == pytest.approx((expected_u, expected_v), abs=1e-6 * cam.width)


def test_without_a_camera_a_scene_has_the_default_one(case1):
    assert case1.camera is None
    cam = scene_camera(case1)
    assert (cam.width, cam.height) == (25, 21) and np.allclose(cam.pose[:3, 2], [0, -1, 0])


@pytest.mark.parametrize("closer", [-1.0, 0.95], ids=["far", "close"])
def test_the_default_resolution_gives_the_default_pixel_size(tmp_path, case1, closer):
    """A stage's camera without a resolution gets pixels of 0.4 cm where it looks at the pool, unless that makes an
    image narrower than MIN_AUTO_WIDTH (a camera close to the tissue): then that many, finer, pixels."""
    from hemosuction.scenes.camera import MIN_AUTO_WIDTH

    spec = CameraSpec.from_camera(default_camera(case1))
    spec.resolution = None
    pool = np.array([5.0, case1.tool_min[1], 4.1])  # the tool box's x–z centre at its lowest height
    spec.pose = spec.pose.copy()
    spec.pose[:3, 3] = pool + (1.0 - closer) * (spec.pose[:3, 3] - pool)
    description = builtin_description("case1", with_solid=True)
    description.camera = spec
    cam = load(write_stage(description, tmp_path / "c.usda")).camera
    depth = float((pool - cam.center) @ cam.pose[:3, 2])
    view = 2.0 * spec.tan_half_x * depth  # the image's width where it meets the pool [cm]
    assert cam.width == max(int(np.ceil(view / 0.4)), MIN_AUTO_WIDTH)
    if closer > 0:
        assert cam.width == MIN_AUTO_WIDTH and depth / cam.fx < 0.1
    else:
        assert cam.width > MIN_AUTO_WIDTH  # twice the default camera's height: 50 pixels
        assert depth / cam.fx == pytest.approx(0.4, rel=0.05)  # one pixel's size where it looks at the pool [cm]
    assert cam.fx == cam.fy  # square pixels


def test_resized_keeps_the_view(case1):
    cam = tilted_camera(case1, 20.0)
    big = cam.resized(4 * cam.width)
    points = np.array([[2.0, 1.0, 3.0], [8.0, 2.5, 6.0]])
    np.testing.assert_allclose((big.project(points) + 0.5) / 4, cam.project(points) + 0.5, rtol=0, atol=0.03)
    with pytest.raises(ValueError, match="width"):
        cam.resized(0)


def _error(tmp_path, edit, **kw) -> str:
    name = f"bad{len(list(tmp_path.iterdir()))}.usda"  # a new file each time: USD keeps an opened layer in memory
    with pytest.raises(SceneError) as info:
        load(_stage_with(tmp_path, edit, name=name, **kw))
    return str(info.value)


def test_bad_cameras_are_refused_naming_prim_and_attribute(tmp_path):
    from pxr import Gf, Sdf, UsdGeom

    def down(camera):
        xf = UsdGeom.Xformable(camera.GetPrim())
        xf.AddTranslateOp().Set(Gf.Vec3d(5.0, 50.0, 4.1))
        xf.AddRotateXOp().Set(-90.0)
        return camera

    msg = _error(tmp_path, lambda s: down(_define(s)).CreateProjectionAttr("orthographic"))
    assert "</Cavity/Endoscope> projection" in msg and "perspective" in msg

    def xform(stage):
        prim = UsdGeom.Xform.Define(stage, "/Cavity/NotACamera").GetPrim()
        prim.CreateAttribute("hemosuction:role", Sdf.ValueTypeNames.String, custom=True).Set("camera")

    assert "needs a UsdGeom.Camera, got a Xform" in _error(tmp_path, xform)

    def two(stage):
        down(_define(stage, "/Cavity/A"))
        down(_define(stage, "/Cavity/B"))

    assert "</Cavity/B> hemosuction:role: a second prim with role \"camera\"" in _error(tmp_path, two)
    msg = _error(tmp_path, lambda s: down(_define(s)).CreateHorizontalApertureOffsetAttr(1.0))
    assert "horizontalApertureOffset: must be 0" in msg
    msg = _error(tmp_path, lambda s: down(_define(s)).CreateFocalLengthAttr(-3.0))
    assert "focalLength: must be a finite number > 0" in msg

    def squashed(stage):
        UsdGeom.Xformable(down(_define(stage)).GetPrim()).AddScaleOp().Set(Gf.Vec3f(1.0, 2.0, 1.0))

    assert "must be a rotation and a translation" in _error(tmp_path, squashed)

    def resolution(stage):
        down(_define(stage)).GetPrim().CreateAttribute("hemosuction:camera:resolution", Sdf.ValueTypeNames.Int2,
                                                       custom=True).Set(Gf.Vec2i(0, 40))

    assert "hemosuction:camera:resolution: (width, height) must each be in 1..4096" in _error(tmp_path, resolution)

    def away(stage):  # at the same place, looking up
        camera = _define(stage)
        xf = UsdGeom.Xformable(camera.GetPrim())
        xf.AddTranslateOp().Set(Gf.Vec3d(5.0, 50.0, 4.1))
        xf.AddRotateXOp().Set(90.0)

    msg = _error(tmp_path, away)
    assert "</Cavity/Endoscope> xformOpOrder: the camera looks 180° from straight down" in msg
    assert "at most 80° from vertical" in msg

    def under(stage):  # below the cavity's floor, looking up at it (it passed, and every correction emptied the pool)
        camera = _define(stage)
        xf = UsdGeom.Xformable(camera.GetPrim())
        xf.AddTranslateOp().Set(Gf.Vec3d(5.0, -8.0, 4.1))
        xf.AddRotateXOp().Set(90.0)

    assert "the camera looks 180° from straight down" in _error(tmp_path, under)

    def sideways(stage):  # level, looking along x
        camera = _define(stage)
        xf = UsdGeom.Xformable(camera.GetPrim())
        xf.AddTranslateOp().Set(Gf.Vec3d(-20.0, 3.0, 4.1))
        xf.AddRotateYOp().Set(-90.0)

    assert "the camera looks 90° from straight down" in _error(tmp_path, sideways)

    def inside(stage):  # inside the tissue under the floor, looking down (it passed, and saw no blood ever)
        camera = _define(stage)
        xf = UsdGeom.Xformable(camera.GetPrim())
        xf.AddTranslateOp().Set(Gf.Vec3d(5.0, 0.3, 4.1))
        xf.AddRotateXOp().Set(-90.0)

    assert "the camera lies inside the tissue" in _error(tmp_path, inside)

    def below(stage):  # looking down, but from under the floor: the cavity is behind it
        camera = _define(stage)
        xf = UsdGeom.Xformable(camera.GetPrim())
        xf.AddTranslateOp().Set(Gf.Vec3d(5.0, -30.0, 4.1))
        xf.AddRotateXOp().Set(-90.0)

    msg = _error(tmp_path, below)
    assert "</Cavity/Endoscope> xformOpOrder: the camera does not look at the cavity" in msg and "behind it" in msg
    assert "it sees no point of the tissue" in msg

    def aside(stage):  # looking down, 40 cm to the side: the cavity is outside its narrow view
        camera = _define(stage)
        xf = UsdGeom.Xformable(camera.GetPrim())
        xf.AddTranslateOp().Set(Gf.Vec3d(45.0, 50.0, 4.1))
        xf.AddRotateXOp().Set(-90.0)

    assert "lies outside its image" in _error(tmp_path, aside)


def test_an_endoscope_close_over_the_pool_is_taken(tmp_path):
    """2 cm over case1's floor, looking straight down, or low over the rim aimed into the pool: the domain's centre
    is behind or beside such a camera, but it sees the cavity."""
    from pxr import Gf, UsdGeom

    def close(stage):
        xf = UsdGeom.Xformable(_define(stage).GetPrim())
        xf.AddTranslateOp().Set(Gf.Vec3d(3.0, 3.0, 1.5))
        xf.AddRotateXOp().Set(-90.0)

    cam = load(_stage_with(tmp_path, close, name="close.usda")).camera
    assert np.allclose(cam.pose[:3, 2], [0, -1, 0]) and cam.width >= 1

    def rim(stage):  # over the x = 10 wall, 4.5 cm up, aimed 50° down toward -x
        xf = UsdGeom.Xformable(_define(stage).GetPrim())
        xf.AddTranslateOp().Set(Gf.Vec3d(10.5, 4.5, 4.1))
        xf.AddRotateYOp().Set(90.0)
        xf.AddRotateXOp().Set(-50.0)

    cam = load(_stage_with(tmp_path, rim, name="rim.usda")).camera
    assert cam.pose[1, 2] < -0.7 and cam.pose[0, 2] < -0.5  # looking down and toward -x


def test_scene_show_names_the_camera(tmp_path, capsys):
    from hemosuction.tools.cli import main

    assert main(["scene", "show", "case1"]) == 0
    assert "camera    default (straight down)" in capsys.readouterr().out
    description = builtin_description("case1", with_solid=True)
    description.camera = CameraSpec.from_camera(tilted_camera(resolve("case1"), 20.0))
    path = write_stage(description, tmp_path / "c.usda")
    assert main(["scene", "show", str(path)]) == 0
    assert "camera    the stage's: at" in capsys.readouterr().out


def test_a_misspelt_camera_attribute_is_named_in_a_warning(tmp_path):
    def typo(stage):
        _looking_down(stage, 50.0, resolution="hemosuction:camera:resolutoin")

    scene = load(_stage_with(tmp_path, typo))
    assert any("</Cavity/Endoscope> hemosuction:camera:resolutoin: not read here, ignored (did you mean "
               "hemosuction:camera:resolution?)" in w for w in scene.warnings), scene.warnings
    assert scene.camera.width != 64  # ignored: the default resolution


def test_a_camera_without_the_role_is_named_in_a_warning(tmp_path, capsys):
    from hemosuction.tools.cli import main

    path = _stage_with(tmp_path, lambda stage: _define(stage, role=False), name="norole.usda")
    scene = load(path)
    assert scene.camera is None
    assert any("</Cavity/Endoscope> is a UsdGeom.Camera without hemosuction:role" in w for w in scene.warnings)
    assert main(["scene", "validate", str(path)]) == 0
    out = capsys.readouterr().out
    assert "the default camera, 1 warning(s)" in out and "without hemosuction:role" in out


def test_a_camera_that_sees_the_pool_as_a_few_pixels_is_warned_of(tmp_path):
    """A tester's camera placed in cm in a stage in metres stood 5 m over the cavity and saw it in 4 of its 3 072
    pixels; the stage validated without a word, and a render showed 0.38 ml of 13. Now the load warns, naming the
    camera's prim, the share of its image on the pool and metersPerUnit; cameras that see the pool do not warn."""
    from pxr import Gf, UsdGeom

    def far(stage):
        _looking_down(stage, 500.0)

    scene = load(_stage_with(tmp_path, far, name="far.usda"))
    said = [w for w in scene.warnings if "the camera sees the pool" in w]
    assert len(said) == 1 and "</Cavity/Endoscope> xformOpOrder:" in said[0]
    assert "of its 64 x 48 image, from " in said[0] and "(metersPerUnit 0.01)?" in said[0]
    share = float(said[0].split("in ")[1].split("%")[0]) / 100
    assert 0.0 < share < 0.02

    def close(stage):
        xf = UsdGeom.Xformable(_define(stage).GetPrim())
        xf.AddTranslateOp().Set(Gf.Vec3d(3.0, 3.0, 1.5))
        xf.AddRotateXOp().Set(-90.0)

    assert not any("sees the pool" in w for w in load(_stage_with(tmp_path, close, name="near.usda")).warnings)
