"""Image files in, network input out: decoding, preprocessing, prefetching and image statistics."""
