"""What `genflow eval` reports: the numbers (`EvalReport`), their JSON form and the terminal table.

`ar` is BOP'19's AR, the mean of AR_VSD, AR_MSSD and AR_MSPD, when VSD could be computed on every
image; where only some images have depth it is the same mean with AR_VSD over those images, and
without VSD the mean of AR_MSSD and AR_MSPD (`ar_vsd` None). `ar_label` says which, so that neither
is mistaken for a BOP'19 AR.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from rich.console import Console
from rich.table import Table

AR_LABEL_BOP19 = "AR = mean(AR_VSD, AR_MSSD, AR_MSPD) (BOP'19)"
AR_LABEL_NO_VSD = "AR = mean(AR_MSSD, AR_MSPD) only: VSD unavailable, not comparable with BOP'19 AR"


def average_recall(ar_vsd: float | None, ar_mssd: float, ar_mspd: float) -> float:
    """The AR of the module docstring: the mean of the three, or of MSSD and MSPD without VSD."""
    parts = [ar_mssd, ar_mspd] + ([ar_vsd] if ar_vsd is not None else [])
    return sum(parts) / len(parts)


@dataclass
class ObjectScores:
    """One object's AR values (mean recall over the thresholds) and counts."""

    obj_id: int
    n_gt: int  # valid ground-truth instances (BOP'19 targets)
    n_est: int  # estimates evaluated (the top inst_count per target)
    ar_vsd: float | None
    ar_mssd: float
    ar_mspd: float

    @property
    def ar(self) -> float:
        return average_recall(self.ar_vsd, self.ar_mssd, self.ar_mspd)


@dataclass
class EvalReport:
    """BOP'19 AR and BOP'24 mAP of one results file on one dataset split."""

    ar_vsd: float | None
    ar_mssd: float
    ar_mspd: float
    n_gt: int  # valid ground truth over all targets
    n_est: int  # estimates evaluated for the BOP'19 AR
    n_rows: int  # rows of the results
    time_per_image: float  # mean over the images of the results, s; -1 if any row has no time
    objects: list[ObjectScores]
    recalls: dict[str, list]  # per kind, the recall at each threshold ([tau][threshold] for VSD)
    map_mssd: float
    map_mspd: float
    n_gt_bop24: int  # instances at least 10% visible in the BOP'24 images
    n_est_bop24: int  # estimates scored for the mAP (at most 100 per image, objects present)
    vsd_note: str | None = None  # why VSD is unavailable, or scored on some images only
    n_images: int = 0  # target images scored
    n_images_with_results: int = 0  # of them, those the results have rows for
    vsd_images: int = 0  # of them, those VSD was scored on (the ones with depth)
    meta: dict = field(default_factory=dict)  # dataset, split, targets file, results file

    @property
    def ar(self) -> float:
        return average_recall(self.ar_vsd, self.ar_mssd, self.ar_mspd)

    @property
    def ar_label(self) -> str:
        if self.ar_vsd is None:
            return AR_LABEL_NO_VSD
        if self.vsd_images < self.n_images:
            return (f"AR = mean(AR_VSD, AR_MSSD, AR_MSPD), AR_VSD on the {self.vsd_images} of {self.n_images} images "
                    "with depth: not comparable with BOP'19 AR")
        return AR_LABEL_BOP19

    @property
    def map(self) -> float:
        return (self.map_mssd + self.map_mspd) / 2.0

    def to_json(self) -> dict:
        return {
            **self.meta,
            "ar": self.ar,
            "ar_label": self.ar_label,
            "ar_vsd": self.ar_vsd,
            "ar_mssd": self.ar_mssd,
            "ar_mspd": self.ar_mspd,
            "vsd_note": self.vsd_note,
            "n_images": self.n_images,
            "n_images_with_results": self.n_images_with_results,
            "vsd_images": self.vsd_images,
            "n_gt": self.n_gt,
            "n_est": self.n_est,
            "n_rows": self.n_rows,
            "time_per_image": self.time_per_image,
            "recalls": self.recalls,
            "objects": {
                str(o.obj_id): {
                    "n_gt": o.n_gt,
                    "n_est": o.n_est,
                    "ar": o.ar,
                    "ar_vsd": o.ar_vsd,
                    "ar_mssd": o.ar_mssd,
                    "ar_mspd": o.ar_mspd,
                }
                for o in self.objects
            },
            "bop24": {
                "map": self.map,
                "map_mssd": self.map_mssd,
                "map_mspd": self.map_mspd,
                "n_gt": self.n_gt_bop24,
                "n_est": self.n_est_bop24,
            },
        }


def _fmt(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.3f}"


def print_report(report: EvalReport, console: Console) -> None:
    """A table per object and overall, then the BOP'24 mAP, the time and what AR averages."""
    title = "BOP'19 average recall" + (f": {report.meta['results']}" if "results" in report.meta else "")
    table = Table(title=title)
    ar_name = "AR" if report.ar_vsd is not None else "AR (no VSD)"
    for name in ("object", "GT", "est", "AR_VSD", "AR_MSSD", "AR_MSPD", ar_name):
        table.add_column(name, justify="right")
    for o in report.objects:
        table.add_row(str(o.obj_id), str(o.n_gt), str(o.n_est), _fmt(o.ar_vsd), _fmt(o.ar_mssd), _fmt(o.ar_mspd), _fmt(o.ar))
    table.add_section()
    table.add_row(
        "all", str(report.n_gt), str(report.n_est), _fmt(report.ar_vsd), _fmt(report.ar_mssd),
        _fmt(report.ar_mspd), f"[bold]{report.ar:.3f}[/bold]",
    )
    console.print(table)
    console.print(report.ar_label + (f" ({report.vsd_note})" if report.vsd_note else ""), markup=False)
    console.print(
        f"BOP'24 mAP {report.map:.3f} (MSSD {report.map_mssd:.3f}, MSPD {report.map_mspd:.3f}; "
        f"{report.n_gt_bop24} visible instances, {report.n_est_bop24} estimates)",
        markup=False,
    )
    time = "unknown" if report.time_per_image < 0 else f"{report.time_per_image:.3f} s"
    console.print(f"mean time per image: {time} ({report.n_rows} result rows)", markup=False)
