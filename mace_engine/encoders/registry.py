"""Build encoders from a spec string (``xfeat``, ``ace:PATH``) or from a map's stored EncoderInfo."""
from __future__ import annotations

from mace_engine.encoders.base import Encoder, EncoderInfo
from mace_engine.errors import MaceError


def make_encoder(spec: str) -> Encoder:
    if spec == "xfeat":
        from mace_engine.encoders.xfeat import XFeatEncoder

        return XFeatEncoder()
    if spec.startswith("ace:"):
        from mace_engine.encoders.ace import AceEncoder

        return AceEncoder(spec[4:])
    raise MaceError(f"unknown encoder {spec!r} (use 'xfeat' or 'ace:PATH')")


def encoder_from_info(info: dict, override: str | None = None) -> Encoder:
    """The encoder a map was built with; ``override`` gives another path to the same weights."""
    enc = make_encoder(override or info["spec"])
    if enc.info.weights_sha256 != info["weights_sha256"]:
        raise MaceError(f"encoder {enc.info.spec!r} has other weights than the map was built with "
                        f"(sha256 {enc.info.weights_sha256[:12]}... vs {info['weights_sha256'][:12]}...)")
    return enc
