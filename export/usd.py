"""OpenUSD: ``UsdVol.ParticleField3DGaussianSplat`` (usd-core >= 26.03) plus ``UsdGeom.Camera`` prims.

Layout: ``/World`` (default prim, Xform) holds ``Splats`` and ``Cameras/<name>``. Stage metadata:
``upAxis = "Y"``, ``metersPerUnit`` from the capture's unit. The engine world is rotated by
``R = y_up_rotation(up)`` as for glTF; R is stored in ``/World``'s customData ``mace:world_to_usd``.
Splat attributes: ``positions`` (point3f), ``orientations`` (quatf, real part first in USDA), ``scales``
(linear), ``opacities`` (linear), ``radiance:sphericalHarmonicsDegree`` and
``radiance:sphericalHarmonicsCoefficients`` ((degree+1)^2 float3 per Gaussian, Gaussian-major).
Cameras look down -Z with +Y up; apertures and focal length are in millimetres for a 36 mm wide sensor,
and the exact K rides in the camera's customData ``mace:K``.
"""
from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

import numpy as np

from . import cameras as cams_mod
from .atomic import atomic_path
from .cameras import CameraRecord
from .conventions import CV_TO_GL_44, centred_intrinsics, wxyz_to_xyzw, xyzw_to_wxyz
from .errors import AssetError
from .splats import SplatSet

SENSOR_WIDTH_MM = 36.0
SUFFIXES = (".usda", ".usdc", ".usd", ".usdz")


def _safe_name(name: str, i: int) -> str:
    out = "".join(c if c.isalnum() or c == "_" else "_" for c in name)
    return out if out and not out[0].isdigit() else f"cam_{i:04d}_{out}"


def _author(stage, s: SplatSet, cameras: list[CameraRecord], R_33: np.ndarray, meters_per_unit: float) -> None:
    from pxr import Gf, UsdGeom, UsdVol, Vt

    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, meters_per_unit)
    world = UsdGeom.Xform.Define(stage, "/World")
    stage.SetDefaultPrim(world.GetPrim())
    world.GetPrim().SetCustomDataByKey("mace:world_to_usd", Vt.DoubleArray(np.asarray(R_33, np.float64).reshape(-1)))
    if s.meta.get("up"):
        world.GetPrim().SetCustomDataByKey("mace:up", s.meta["up"])
    p = UsdVol.ParticleField3DGaussianSplat.Define(stage, "/World/Splats")
    p.CreatePositionsAttr(Vt.Vec3fArray.FromNumpy(s.positions_N3))
    p.CreateOrientationsAttr(Vt.QuatfArray.FromNumpy(np.ascontiguousarray(wxyz_to_xyzw(s.rotations_N4))))  # Gf memory: x, y, z, w
    p.CreateScalesAttr(Vt.Vec3fArray.FromNumpy(s.scales_N3))
    p.CreateOpacitiesAttr(Vt.FloatArray.FromNumpy(s.opacities_N))
    p.CreateRadianceSphericalHarmonicsDegreeAttr(s.sh_degree)
    p.CreateRadianceSphericalHarmonicsCoefficientsAttr(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(s.sh_NK3.reshape(-1, 3))))
    lo, hi = s.bounds()
    p.CreateExtentAttr(Vt.Vec3fArray([Gf.Vec3f(*lo.tolist()), Gf.Vec3f(*hi.tolist())]))
    p.CreateDisplayColorPrimvar().Set(Vt.Vec3fArray.FromNumpy(s.colors_N3))
    if not cameras:
        return
    UsdGeom.Scope.Define(stage, "/World/Cameras")
    T = np.eye(4)
    T[:3, :3] = R_33
    for i, c in enumerate(cameras):
        if not c.localized:
            continue
        cam = UsdGeom.Camera.Define(stage, f"/World/Cameras/{_safe_name(c.name, i)}")
        px_mm = SENSOR_WIDTH_MM / c.width
        K = c.K_33
        cam.CreateFocalLengthAttr(float(K[0, 0] * px_mm))
        cam.CreateHorizontalApertureAttr(float(c.width * px_mm))
        cam.CreateVerticalApertureAttr(float(c.height * px_mm * K[0, 0] / K[1, 1]))
        # principal point offset from the image centre (USD: +x right, +y up on the film back)
        cam.CreateHorizontalApertureOffsetAttr(float((K[0, 2] - (c.width - 1) / 2) * px_mm))
        cam.CreateVerticalApertureOffsetAttr(float(-(K[1, 2] - (c.height - 1) / 2) * px_mm * K[0, 0] / K[1, 1]))
        cam.CreateClippingRangeAttr(Gf.Vec2f(0.01, 10000.0))
        M = T @ c.c2w_44 @ CV_TO_GL_44
        cam.AddTransformOp().Set(Gf.Matrix4d(M.T.tolist()))  # Gf matrices are row-vector convention
        prim = cam.GetPrim()
        prim.SetCustomDataByKey("mace:K", Vt.DoubleArray(K.reshape(-1)))
        prim.SetCustomDataByKey("mace:name", c.name)
        prim.SetCustomDataByKey("mace:size", Vt.IntArray([c.width, c.height]))
        prim.SetCustomDataByKey("mace:status", c.status)
        prim.SetCustomDataByKey("mace:inliers", int(c.inliers))
        if c.expert is not None:
            prim.SetCustomDataByKey("mace:expert", int(c.expert))


def write_usd(path: Path, splats: SplatSet, cameras: list[CameraRecord] = (), R_33: np.ndarray = np.eye(3),
              meters_per_unit: float = 1.0) -> None:
    """Write ``.usda`` / ``.usdc`` / ``.usd`` / ``.usdz`` atomically."""
    from pxr import Usd, UsdUtils

    path = Path(path)
    if path.suffix.lower() not in SUFFIXES:
        raise AssetError(path, f"USD files end in {', '.join(SUFFIXES)}")
    s = splats.checked(str(path)).transformed(R_33)
    with atomic_path(path) as tmp:
        if path.suffix.lower() == ".usdz":
            work = Path(tempfile.mkdtemp(prefix=".usdz-", dir=path.parent))
            try:
                layer = work / f"{path.stem}.usdc"
                stage = Usd.Stage.CreateNew(str(layer))
                _author(stage, s, list(cameras), R_33, meters_per_unit)
                stage.GetRootLayer().Save()
                del stage
                tmp.unlink()
                if not UsdUtils.CreateNewUsdzPackage(str(layer), str(tmp)):
                    raise AssetError(path, "USD could not write the .usdz package")
            finally:
                shutil.rmtree(work, ignore_errors=True)
        else:
            tmp.unlink()  # USD refuses to create a layer over an existing file
            stage = Usd.Stage.CreateNew(str(tmp))
            _author(stage, s, list(cameras), R_33, meters_per_unit)
            stage.GetRootLayer().Save()
            del stage


def read_usd(path: Path) -> tuple[SplatSet, list[CameraRecord]]:
    """Splats (the first ParticleField3DGaussianSplat) and cameras, back in the engine world; a file USD cannot
    read, or whose splat attributes do not fit together, is an ``AssetError`` naming it."""
    from pxr import Tf, Usd

    path = Path(path)
    try:
        stage = Usd.Stage.Open(str(path)) if path.exists() else None
        if stage is None:
            raise AssetError(path, "not a readable USD file")
        return _read_stage(path, stage)
    except AssetError:
        raise
    except Tf.ErrorException as e:  # a crate file's arrays are read lazily: damage shows at the first read
        raise AssetError(path, f"not a readable USD file ({_tf_message(e)})") from None
    except (ValueError, TypeError) as e:  # arrays of the wrong length or type for their attribute
        raise AssetError(path, f"malformed splat or camera data ({e})") from None


def _tf_message(e: Exception) -> str:
    """The last line of a USD error, at most 200 characters. USD's message can quote the damaged file's bytes,
    which are not always UTF-8: then only that much is said."""
    try:
        lines = [line.strip() for line in str(e).splitlines() if line.strip()]
    except UnicodeDecodeError:
        return "USD's message about it is not valid UTF-8"
    return lines[-1][:200] if lines else type(e).__name__


def _read_stage(path: Path, stage) -> tuple[SplatSet, list[CameraRecord]]:
    """``read_usd`` on an opened stage."""
    from pxr import Usd, UsdGeom, UsdVol

    prims = [p for p in stage.Traverse() if p.IsA(UsdVol.ParticleField3DGaussianSplat)]
    if not prims:
        raise AssetError(path, "no ParticleField3DGaussianSplat prim")
    p = UsdVol.ParticleField3DGaussianSplat(prims[0])
    world = stage.GetDefaultPrim()
    stored = world.GetCustomDataByKey("mace:world_to_usd") if world else None
    R = np.eye(3) if stored is None else np.asarray(stored, dtype=np.float64).reshape(3, 3)

    def arr(attr, width):
        v = attr.Get()
        if v is None:
            raise AssetError(path, f"{attr.GetName()} is not authored")
        return np.asarray(v, dtype=np.float32).reshape(-1, width) if width > 1 else np.asarray(v, dtype=np.float32)

    pos = arr(p.GetPositionsAttr(), 3)
    n = len(pos)
    q = p.GetOrientationsAttr().Get()
    rot = xyzw_to_wxyz(np.asarray(q, dtype=np.float32).reshape(-1, 4)) if q is not None else np.tile([1, 0, 0, 0], (n, 1))
    degree = p.GetRadianceSphericalHarmonicsDegreeAttr().Get()
    coeffs = arr(p.GetRadianceSphericalHarmonicsCoefficientsAttr(), 3)
    if len(coeffs) != n * (degree + 1) ** 2:
        raise AssetError(path, f"{len(coeffs)} SH coefficients for {n} Gaussians of degree {degree}")
    sh = coeffs.reshape(n, (degree + 1) ** 2, 3)
    up = world.GetCustomDataByKey("mace:up") if world else None
    s = SplatSet(pos, rot, arr(p.GetScalesAttr(), 3), arr(p.GetOpacitiesAttr(), 1), sh,
                 {"up": up} if up else {}).checked(str(path)).transformed(R.T)
    cams = []
    for prim in stage.Traverse():
        if not prim.IsA(UsdGeom.Camera):
            continue
        M = np.asarray(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(Usd.TimeCode.Default()), np.float64).T
        K = prim.GetCustomDataByKey("mace:K")
        size = prim.GetCustomDataByKey("mace:size")
        gc = UsdGeom.Camera(prim).GetCamera()
        if K is None or size is None:  # a camera authored elsewhere: K from the film back, 1000 px wide
            w = 1000
            px_mm = gc.horizontalAperture / w
            h = int(round(gc.verticalAperture / px_mm))
            f = gc.focalLength / px_mm
            K, size = centred_intrinsics(f, w, h).ravel().tolist(), [w, h]
        d = {"name": prim.GetCustomDataByKey("mace:name") or prim.GetName(), "K": list(K), "width": size[0],
             "height": size[1], "c2w": (M @ CV_TO_GL_44).tolist(), "status": prim.GetCustomDataByKey("mace:status") or "localized",
             "inliers": prim.GetCustomDataByKey("mace:inliers") or 0, "expert": prim.GetCustomDataByKey("mace:expert")}
        cams.append(cams_mod.camera_from_dict(d, str(path)))
    return s, cams_mod.transformed(cams, R.T)


def validate_usd(path: Path) -> list[str]:
    """Every registered ``UsdValidation`` validator run on the stage; the errors as strings ([] = clean)."""
    from pxr import Usd, UsdValidation

    stage = Usd.Stage.Open(str(path))
    reg = UsdValidation.ValidationRegistry()
    ctx = UsdValidation.ValidationContext(reg.GetOrLoadAllValidators())
    return [f"{e.GetName()}: {e.GetMessage()}" for e in ctx.Validate(stage)]
