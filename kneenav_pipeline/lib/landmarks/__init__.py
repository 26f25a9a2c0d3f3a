"""Anatomical landmarks (thesis chapter 5): model-frame definitions, their projection into frames
(labels), the post-processing of network outputs, and the errors of both prediction methods."""
