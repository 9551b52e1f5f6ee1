"""The multi-track experiments: the coach and the AI on every race track, and one model for
many tracks (see configs/tracks/split.py for which tracks train and which stay out)."""
