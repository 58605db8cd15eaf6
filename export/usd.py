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
import sys
import tempfile
from pathlib import Path

import numpy as np

from . import cameras as cams_mod
from . import usd_process
from .atomic import atomic_path
from .cameras import CameraRecord
from .conventions import CV_TO_GL_44, centred_intrinsics, wxyz_to_xyzw, xyzw_to_wxyz
from .errors import AssetError
from .memory_cap import LIMIT_ENV, GiB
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


def require_pxr() -> None:
    """Raise ImportError, saying what to install, unless this Python's ``pxr`` has the 3DGS schema (usd-core
    >= 26.03; a Blender's own USD may be older)."""
    try:
        from pxr import Usd, UsdVol
    except ImportError as e:
        raise ImportError(f"USD files need usd-core's pxr module (>= 26.03) in {sys.executable} ({e})") from None
    if not hasattr(UsdVol, "ParticleField3DGaussianSplat"):
        raise ImportError(f"the pxr module in {sys.executable} is USD {'.'.join(map(str, Usd.GetVersion()))}, "
                          "without UsdVol.ParticleField3DGaussianSplat: USD splats need usd-core >= 26.03")


def write_usd(path: Path, splats: SplatSet, cameras: list[CameraRecord] = (), R_33: np.ndarray = np.eye(3),
              meters_per_unit: float = 1.0) -> None:
    """Write ``.usda`` / ``.usdc`` / ``.usd`` / ``.usdz`` atomically."""
    require_pxr()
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
    read, or whose splat attributes do not fit together, is an ``AssetError`` naming it. USD reads it in a child
    process (:mod:`export.usd_process`): a damaged file can crash usd-core or make it fill gigabytes."""
    path = Path(path)
    if not path.is_file():
        raise AssetError(path, "not a readable USD file")
    return usd_process.read_in_child(path)


def read_usd_here(path: Path, cap: int | None = None) -> tuple[SplatSet, list[CameraRecord]]:
    """``read_usd`` in this process, which a damaged file can crash; ``cap``: the memory ceiling (bytes) it runs
    under, if any, for the error's advice."""
    from pxr import Tf, Usd

    try:
        stage = Usd.Stage.Open(str(path))
        if stage is None:
            raise AssetError(path, "not a readable USD file")
        return _read_stage(path, stage)
    except AssetError:
        raise
    except (Tf.ErrorException, MemoryError) as e:  # a crate file's arrays are read lazily: damage shows then
        raise AssetError(path, f"not a readable USD file ({_tf_message(e)}){_cap_note(cap, e)}") from None
    except (ValueError, TypeError) as e:  # arrays of the wrong length or type for their attribute
        raise AssetError(path, f"malformed splat or camera data ({e})") from None


def _cap_note(cap: int | None, e: Exception) -> str:
    """What to do if a sound file needs more than the ceiling ``memory_cap`` put on USD's read: said where the
    read ran under one and failed as an allocation over it does (USD reports a C++ exception while unpacking)."""
    allocation = isinstance(e, MemoryError) or "exception thrown" in (_text(e) or "")
    if cap is None or not allocation:
        return ""
    return f"; it was read with at most {cap / GiB:.1f} GiB more memory: set {LIMIT_ENV} to allow more or 0 for no limit"


def _text(e: Exception) -> str | None:
    """``str(e)``, or None where USD's message quotes a damaged file's bytes that are not UTF-8."""
    try:
        return str(e)
    except UnicodeDecodeError:
        return None


def _tf_message(e: Exception) -> str:
    """USD's own words for its error, at most 200 characters: the quoted message of the last line that says more
    than "Failed to open layer". USD's message can quote the damaged file's bytes, which are not always UTF-8:
    then only that much is said."""
    text = _text(e)
    if text is None:
        return "USD's message about it is not valid UTF-8"
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    said = [line.split(" : '", 1)[1].rstrip("'") if " : '" in line else line for line in lines]
    useful = [m for m in said if not m.startswith("Failed to open layer")] or said
    return useful[-1][:200] if useful else type(e).__name__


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
