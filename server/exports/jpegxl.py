"""The JPEG XL numcodecs codec as UMI's training code registers it.

UMI (`diffusion_policy/codecs/imagecodecs_numcodecs.py`) registers its own class under the
id `imagecodecs_jpegxl`, and numcodecs rebuilds a codec from the stored config by calling
that class with every stored key. The stored config must therefore hold exactly the
parameters UMI's class takes. imagecodecs' own `Jpegxl` numcodecs class stores two more
(`bitspersample`, `squeeze`), which make UMI's loader raise TypeError, and turns
`lossless=None` into lossless (about 3x larger at level 99), so it is not used here.
"""

from __future__ import annotations

import imagecodecs
import numcodecs
import numpy as np
from numcodecs.abc import Codec

CODEC_ID = "imagecodecs_jpegxl"
UMI_PARAMETERS = (
    "level",
    "effort",
    "distance",
    "lossless",
    "decodingspeed",
    "photometric",
    "planar",
    "usecontainer",
    "index",
    "keeporientation",
    "numthreads",
)
DEFAULT_LEVEL = 99  # UMI's 07_generate_replay_buffer.py default (--compression_level)


class JpegXl(Codec):
    """JPEG XL for one image chunk (1, H, W, C) or (H, W, C); UMI's parameters only."""

    codec_id = CODEC_ID

    def __init__(
        self,
        level=None,
        effort=None,
        distance=None,
        lossless=None,
        decodingspeed=None,
        photometric=None,
        planar=None,
        usecontainer=None,
        index=None,
        keeporientation=None,
        numthreads=None,
    ):
        self.level = level
        self.effort = effort
        self.distance = distance
        self.lossless = bool(lossless)  # as UMI stores it: false, not null
        self.decodingspeed = decodingspeed
        self.photometric = photometric
        self.planar = planar
        self.usecontainer = usecontainer
        self.index = index
        self.keeporientation = keeporientation
        self.numthreads = numthreads

    def encode(self, buf):
        image = np.asarray(buf)
        if image.ndim > 3 and int(np.prod(image.shape[:-3])) == 1:
            image = image.reshape(image.shape[-3:])  # one frame per chunk
        return imagecodecs.jpegxl_encode(
            image,
            level=self.level,
            effort=self.effort,
            distance=self.distance,
            lossless=self.lossless,
            decodingspeed=self.decodingspeed,
            photometric=self.photometric,
            planar=self.planar,
            usecontainer=self.usecontainer,
            numthreads=self.numthreads,
        )

    def decode(self, buf, out=None):
        return imagecodecs.jpegxl_decode(
            buf,
            index=self.index,
            keeporientation=self.keeporientation,
            numthreads=self.numthreads,
            out=out,
        )


def umi_compressor(
    level: int | None = DEFAULT_LEVEL, effort: int | None = None, lossless: bool = False
) -> JpegXl:
    """The compressor UMI's replay-buffer script gives its image arrays (`effort` None
    there: imagecodecs' default, 5 in imagecodecs 2026.3; the export's default, 2, encodes
    several times faster: docs/exports.md)."""
    return JpegXl(level=level, effort=effort, lossless=lossless, numthreads=1)


def register() -> None:
    """Register this class under UMI's codec id (replacing imagecodecs' entry point)."""
    numcodecs.register_codec(JpegXl)
