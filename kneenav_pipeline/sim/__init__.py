"""The simulator: bone models, TKA scene, D435 sensor model, RealSense writers, ground truth.

Uses lib/ (camera models, atomic writes); lib/ never imports sim/.
"""
