"""Trained models applied to any footage (``kneenav predict``): a video, a folder of images or a
RealSense file that is not a session.

:mod:`.reader` streams frames at a fixed rate, :mod:`.inference` loads the model versions and
segments and locates landmarks batch by batch, :mod:`.outputs` writes what a person and a script
read (masks, overlays, the table, the overlay video, the scores against labels), :mod:`.run`
ties them together.
"""
