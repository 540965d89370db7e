"""Readers and writers: video and dataset sources, frame sets, EXR, PLY, TUM, COLMAP."""
