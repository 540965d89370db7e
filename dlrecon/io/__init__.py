"""Readers and writers for the file formats dlrecon exchanges with other tools."""
