"""Terminal progress: bars that name what they work on and show an ETA only once it means something."""

from __future__ import annotations

from tqdm import tqdm

# an ETA is shown once this much time has passed and this share of the work is done
ETA_AFTER_S = 3.0
ETA_AFTER_SHARE = 0.03


class _Bar(tqdm):
    @property
    def format_dict(self):
        d = super().format_dict
        total, n, elapsed = d.get("total"), d.get("n", 0), d.get("elapsed", 0.0)
        if not total or elapsed < ETA_AFTER_S or n < max(1, ETA_AFTER_SHARE * total):
            d["rate"] = None  # tqdm then prints '?' for the rate and the time left
        return d


def bar(total: int, desc: str, unit: str = "it") -> tqdm:
    """A progress bar on stderr, cleared when done."""
    return _Bar(total=total, desc=desc, unit=unit, leave=False, dynamic_ncols=True)


def wrap(iterable, total: int, desc: str, unit: str = "it"):
    """``iterable`` with a progress bar (see ``bar``)."""
    return _Bar(iterable, total=total, desc=desc, unit=unit, leave=False, dynamic_ncols=True)
