"""Devices and files: cameras, CAN link, track files, recorder."""
