"""Frozen dense encoders at output stride 8: ``xfeat`` (default) and ``ace:PATH``."""
from mace_engine.encoders.base import Encoder, EncoderInfo, cell_centers
from mace_engine.encoders.registry import encoder_from_info, make_encoder

__all__ = ["Encoder", "EncoderInfo", "cell_centers", "encoder_from_info", "make_encoder"]
