"""`genflow eval`: read a results CSV, score it on a BOP dataset, print the table, write the JSON.

Results that cover only some of the target images score 0 on the others, as in BOP: a run on part
of a dataset is then told so (`--only-present` scores the images it covers alone).
"""

from __future__ import annotations

from pathlib import Path

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

from .. import terminal
from ..errors import InputError
from ..io.bop import BopDataset, read_targets
from ..io.outputs import check_output_file
from ..io.jsonfile import write_json
from ..io.results import parse_results_filename, read_result_rows
from .evaluation import evaluate
from .report import EvalReport, print_report


class _VsdProgress:
    """A progress bar that appears only once VSD starts (so that input errors print alone)."""

    def __init__(self, console: Console):
        self.console = console
        self.bar: Progress | None = None

    def __call__(self, done: int, total: int) -> None:
        if self.bar is None:
            columns = (TextColumn("VSD"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn())
            self.bar = Progress(*columns, console=self.console, transient=True)
            self.bar.start()
            self.task = self.bar.add_task("vsd", total=total)
        self.bar.update(self.task, completed=done)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.stop()


def check_split_name(results_path: Path, dataset: BopDataset) -> None:
    """InputError for a results file that BOP's name (METHOD_DATASET-SPLIT[-TYPE].csv) gives to
    another split of this dataset: the toolkit would score it on that split, and its rows, of the
    same scenes and images, would score here on the wrong ground truth. Other names are not BOP's
    and say nothing of a split."""
    try:
        _, _, split, split_type = parse_results_filename(results_path)
    except InputError:
        return
    named = split + (f"_{split_type}" if split_type else "")
    if named != dataset.split_dir.name and (dataset.root / named).is_dir():
        raise InputError(results_path, f"is named for split {named!r} of the dataset, not {dataset.split_dir.name!r}: "
                                       f"give --split {named}, or rename the file")


def check_json_output(json_path: Path, dataset: BopDataset, inputs: list[Path]) -> None:
    """InputError for a --json that would overwrite what eval reads: one of `inputs` (the results,
    the targets and the dataset's JSON files, compared as files), or any file in the folders eval
    reads meshes and images from, the models' and the split's (which of their files it reads
    depends on the targets and the results, so none of them is written over)."""
    check_output_file(json_path, {"an input file": inputs})
    target = json_path.resolve()
    for folder in (dataset.models_dir(eval=True), dataset.split_dir):
        if folder.resolve() in target.parents:
            raise InputError(json_path, f"lies in {folder}, whose models and images eval reads; an output never goes "
                                        "among the inputs: write elsewhere")


def run_eval(
    results_path: Path,
    dataset_root: Path,
    split: str = "test",
    targets_path: Path | None = None,
    json_path: Path | None = None,
    vsd: bool = True,
    only_present: bool = False,
    out: Console | None = None,
    err: Console | None = None,
) -> EvalReport:
    """Evaluate one results file (with `only_present`, on the target images it has rows for); the
    table goes to `out`, VSD's progress bar to `err` (by default the terminal's, which -q silences)."""
    out = out or terminal.stdout
    err = err or terminal.stderr
    dataset = BopDataset(dataset_root, split)
    check_split_name(results_path, dataset)
    targets_file = Path(targets_path) if targets_path is not None else dataset.targets_path()
    targets = read_targets(targets_file)
    rows = read_result_rows(results_path)
    if not rows:
        raise InputError(results_path, "holds no estimates: there is nothing to score (a run that wrote no rows failed)")
    if json_path is not None:  # before VSD's minutes, not after
        scene_files = [dataset.scene_dir(s) / name for s in {t.scene_id for t in targets}
                       for name in ("scene_gt.json", "scene_gt_info.json", "scene_camera.json")]
        inputs = [results_path, targets_file, dataset.root / "camera.json", dataset.models_dir(eval=True) / "models_info.json"]
        check_json_output(Path(json_path), dataset, inputs + scene_files)
    bar = _VsdProgress(err)
    try:
        report = evaluate([row for _, row in rows], dataset, targets, vsd=vsd, only_present=only_present,
                          results_path=results_path, targets_path=targets_file, line_numbers=[n for n, _ in rows],
                          progress=bar)
    finally:
        bar.close()
    report.meta.update({"results": str(results_path), "targets": str(targets_file)})
    print_report(report, out)
    if json_path is not None:
        write_json(json_path, report.to_json())
    if report.n_images_with_results < report.n_images:  # last, under the table it qualifies
        terminal.warn(f"results cover {report.n_images_with_results} of {report.n_images} target images; the others score 0; "
                      "--only-present scores those images alone")
    return report
