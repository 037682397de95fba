"""Tracking quality against ground-truth masks: purity, id switches, fragmentation, coverage."""

from __future__ import annotations

from typing import Iterable

import numpy as np


def track_quality(pairs: Iterable[tuple[np.ndarray, np.ndarray]], min_detections: int = 3,
                  min_frames_seen: int = 10, min_area: int = 30) -> dict:
    """``pairs`` yields (track label image, ground-truth mask) per frame.

    - purity: per track, the share of its masks whose majority ground-truth id is the
      track's own (its most frequent majority id; the floor, id 0, counts as a wrong id);
    - id switches: how often a track's majority id changes from one mask to the next;
    - fragmentation: tracks per ground-truth object, over objects that own a track;
    - coverage: share of objects seen in at least ``min_frames_seen`` frames that own a
      track with at least ``min_detections`` masks.
    """
    majority: dict[int, list[int]] = {}
    seen = np.zeros(0, np.int64)
    for labels, gt in pairs:
        labels = labels.astype(np.int64).ravel()
        g = gt.astype(np.int64).ravel()
        ng = int(g.max()) + 1
        if len(seen) < ng:
            seen = np.pad(seen, (0, ng - len(seen)))
        area = np.bincount(g, minlength=ng)
        seen[:ng] += area >= min_area
        on = labels > 0
        if not on.any():
            continue
        key = labels[on] * ng + g[on]
        uk, cnt = np.unique(key, return_counts=True)
        t, obj = uk // ng, uk % ng
        order = np.lexsort((cnt, t))  # per track, the largest count last
        t, obj = t[order], obj[order]
        last = np.r_[t[1:] != t[:-1], True]
        for tid, o in zip(t[last], obj[last]):
            majority.setdefault(int(tid), []).append(int(o))
    tracks = {t: np.array(v) for t, v in majority.items() if len(v) >= min_detections}
    purity, switches, owner = [], 0, {}
    for t, v in tracks.items():
        vals, counts = np.unique(v, return_counts=True)
        own = int(vals[np.argmax(counts)])
        purity.append(float(np.mean(v == own)) if own != 0 else 0.0)
        switches += int(np.sum(v[1:] != v[:-1]))
        if own != 0:
            owner.setdefault(own, []).append(t)
    eligible = np.flatnonzero(seen >= min_frames_seen)
    eligible = eligible[eligible > 0]
    covered = [o for o in eligible if o in owner]
    return {"tracks": len(tracks), "purity": float(np.mean(purity)) if purity else 0.0,
            "id_switches": switches, "id_switches_per_track": switches / max(1, len(tracks)),
            "fragmentation": float(np.mean([len(v) for v in owner.values()])) if owner else 0.0,
            "coverage": len(covered) / len(eligible) if len(eligible) else 0.0,
            "objects_eligible": int(len(eligible)), "objects_covered": len(covered)}
