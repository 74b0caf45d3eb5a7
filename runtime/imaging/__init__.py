"""Image files in, network input out: decoding, preprocessing, prefetching and image statistics."""

from .images import list_images, read_image
from .preprocess import l2n, power_mean, resize_max_side, scale_sides, to_input

__all__ = [
    "l2n",
    "list_images",
    "power_mean",
    "read_image",
    "resize_max_side",
    "scale_sides",
    "to_input",
]
