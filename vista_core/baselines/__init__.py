"""Baselines the paper compares VISTA with (§IV-A), evaluated under the same protocol.

``orb_ransac``  appearance: ORB features per keyframe, ratio-test matching, RANSAC verification
``sos_match``   objects: SOS-Match style id-order submaps, an object-size term in CLIPPER
"""
