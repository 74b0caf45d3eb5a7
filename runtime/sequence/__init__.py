"""Time and rigs: frame sequences, the motion model over database charts, camera rigs, the stream."""
