"""Classical stereo on the rectified pair: the reference a user without truth can compare the
networks' depth with, and the proxy labels (Depth Hints) of training."""
