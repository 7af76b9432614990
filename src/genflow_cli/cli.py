"""The `genflow` command: one thin Typer function per subcommand, the work lives in the modules.
The pose commands turn their options into a `config.PipelineConfig`, build the stages from it
(`build.py`) and run them over the images (`pipeline.py`).

`main()` is the console script. It turns every `InputError` into one line on stderr and exit code 2,
so that bad input never shows a traceback, and Ctrl-C into one line and exit code 130. Exit code 1:
the run went on past images it had to skip (each one reported).
"""

from __future__ import annotations

import logging
import os
import sys
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console
from typer.core import TyperGroup
from rich.logging import RichHandler
from rich.markup import escape

from . import __version__
from .build import build_pose_estimator, check_checkpoints, make_refiner
from .cluster import RAY_CPUS, RAY_EXTRA, estimate_on_ray
from .config import DEFAULT_DEVICE, CoarseConfig, PipelineConfig, RefineConfig, SearchConfig, SelectionConfig, StartsConfig, TemplateConfig
from .device import DEVICE_HELP, resolve_device
from .errors import InputError, Interrupted
from .io.bop import BopDataset
from .io.meshes import DEFAULT_UNITS, MeshLibrary
from .io.poses_json import FORMAT, FORMAT_HELP, FORMATS, check_format
from .pipeline import prepare_jobs
from .synth.world import FEATURES
from .terminal import note, set_quiet, stderr
from .track import ITERATIONS as TRACK_ITERATIONS, LOST_CERTAINTY
from .train.coarse import CoarseTrainConfig
from .train.refiner import TrainConfig
from .viz import draw_poses

WITHOUT_HELP = (f"World features to leave out of the training samples, comma-separated: {', '.join(FEATURES)} (masked and "
                "mask-error: refiner samples only; photos, meshes and cutouts need `make assets`).")

EXIT_INPUT_ERROR = 2
log = logging.getLogger("genflow")
EXIT_INTERRUPTED = 130

class _Commands(TyperGroup):
    """The command group: a Ctrl-C that leaves a command (after the command's own handling, such as
    the trainers' checkpoint) becomes `Interrupted`, which `main` reports in one line. Typer would
    turn the KeyboardInterrupt into a silent exit (or "Aborted!" and exit 1, by its version)."""

    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except KeyboardInterrupt as exc:
            raise Interrupted(*exc.args) from None


app = typer.Typer(
    cls=_Commands,
    name="genflow",
    help="6D pose estimation of novel objects from RGB(-D) images and their CAD meshes (GenFlow, CVPR 2024).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def flag(default: bool, *names: str, **options):
    """A boolean option, shown in --help as the flag it is (no `<bool>` value hint)."""
    return typer.Option(default, *names, metavar=" ", **options)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"genflow {__version__}")
        raise typer.Exit()


@app.callback()
def _main(
    version: bool = flag(False, "--version", callback=_version, is_eager=True, help="Print the version and exit."),
    verbose: bool = flag(False, "--verbose", "-v", help="Log debug messages, and a line per image of a run (its stages' seconds)."),
    quiet: bool = flag(False, "--quiet", "-q", help="Print nothing but errors (no progress, timings or notes): for scripts."),
) -> None:
    if verbose and quiet:
        raise InputError(None, "give -v or -q, not both")
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format="%(message)s",  # a console of its own: -q silences the terminal's, never the errors
        handlers=[RichHandler(console=Console(stderr=True), show_time=False, show_path=False, markup=False)],
    )
    logging.getLogger("genflow").setLevel(logging.DEBUG if verbose else logging.ERROR if quiet else logging.INFO)
    logging.getLogger("PIL").setLevel(logging.INFO)  # its chunk-by-chunk debug lines are not ours
    set_quiet(quiet)


ImagesArg = typer.Argument(..., help="An image file, or a folder of images (png, jpg, tif).")
MeshesOpt = typer.Option(..., "--meshes", help="Folder of meshes (BOP names obj_NNNNNN.ply or an objects.json mapping), or one BOP-named mesh file.")
CameraOpt = typer.Option(..., "--camera", help="camera.json (one K for all images) or a BOP scene_camera.json.")
UnitsOpt = typer.Option(DEFAULT_UNITS, "--mesh-units", help="Unit of the mesh files: mm (BOP), cm or m.")


BackendOpt = typer.Option(PipelineConfig.backend, "--backend", help="Flow backend: genflow (the learned network; the default, it measures better on lmo-dev) or classical (weights-free).")
RefineBackendOpt = typer.Option(PipelineConfig.backend, "--backend", help="Flow backend: genflow (the learned network; the default, it measures better on lmo-dev); classical (weights-free); oracle (ground-truth flow; benchmarks, needs --dataset).")
CheckpointOpt = typer.Option(None, "--checkpoint", help="GenFlow checkpoint for --backend genflow (default: the shipped one).")
HypothesesOpt = typer.Option(None, "--hypotheses", help=f"Coarse hypotheses refined per detection; the best refined one is kept (1 = winner takes all). Default: {CoarseConfig.hypotheses}, {TemplateConfig.hypotheses} for a masked detection the templates start.")
IterationsOpt = typer.Option(RefineConfig.iterations, "--iterations", help="Outer refinement iterations.")
ScorerOpt = typer.Option(PipelineConfig.scorer, "--scorer", help="Coarse scorer of the hypotheses (and of the refined ones): classical (mask, edges, colour; weights-free), learned (the coarse model, at its checkpoint's crop size; one ships) or auto (classical for a detection with a mask; a box alone gets half its hypotheses from each: where each measures best).")
CoarseCheckpointOpt = typer.Option(None, "--coarse-checkpoint", help="Coarse-model checkpoint for --scorer learned or auto (default: the shipped one).")
CoarseSearchOpt = typer.Option(SearchConfig.rounds, "--coarse-search", help=f"Rounds of local search around the best distinct coarse hypotheses, {SearchConfig.samples} renders each (0: none; the hypotheses are the templates' best, or with --no-templates the paper's 2M = 208).")
TemplatesOpt = flag(TemplateConfig.views > 0, "--templates/--no-templates", help="Rank a masked detection's rotations against templates of the object (rendered once and cached) before rendering any; --no-templates: the paper's 2M.")
DeviceOpt = typer.Option(DEFAULT_DEVICE, "--device", help=DEVICE_HELP)
FormatOpt = typer.Option(None, "--format", help=FORMAT_HELP + " Default: json for an --out ending in .json, else csv; "
                         "one that contradicts an --out ending in .csv or .json is refused.")
FORMATS_BY_SUFFIX = {f".{fmt}": fmt for fmt in FORMATS}  # the format an --out's name says
WorkersOpt = typer.Option(None, "--workers", help="Processes on this machine, one thread each, that take the images in turn (default: on a CPU one per core, as many as the memory holds; 1 on a GPU).")
RefineInMaskOpt = flag(SelectionConfig.refine_in_mask, "--refine-in-mask/--refine-whole-crop", help="Where a detection has a mask, the refiner sees the image blanked outside it (default) or the whole crop.")


def _output_format(fmt: Optional[str], out: Path) -> str:
    """--format, checked; without it, the one --out is named for, so that a .json file never holds
    CSV text (else csv, BOP's). A --format that contradicts --out's name (.csv or .json) is refused
    before any work, since the file would hold the other format's text; another suffix takes either."""
    named = FORMATS_BY_SUFFIX.get(out.suffix.lower())
    if fmt is None:
        return named or FORMAT
    check_format(fmt)
    if named is not None and named != fmt:
        raise InputError(None, f"--out {out} is named for {named.upper()} but --format {fmt} was given")
    return fmt


def _one_source(what: str, inputs: Optional[Path], dataset: Optional[Path], camera: Optional[Path], depth: Optional[Path],
                dataset_only: dict[str, tuple[bool, str]]) -> None:
    """InputError unless exactly one of the image-folder input (`what`) and --dataset is given, and
    the options that only one mode reads come with it (not ignored in silence): --camera and --depth
    without --dataset, those of `dataset_only` ({option: (given, what to do instead)}) with it."""
    if (inputs is None) == (dataset is None):
        raise InputError(None, f"give either {what} (with --meshes and --camera) or --dataset")
    if dataset is not None:
        for option, given, own in (("--camera", camera, "cameras are its scene_camera.json"),
                                   ("--depth", depth, "depth is its own (--no-depth leaves it out)")):
            if given is not None:
                raise InputError(given, f"{option} is for {what}: a --dataset's {own}")
    for option, (given, instead) in dataset_only.items():
        if given and dataset is None:
            raise InputError(None, f"{option} is for --dataset; with {what}, {instead}")


@app.command()
def estimate(
    images: Path = ImagesArg,
    meshes: Path = MeshesOpt,
    camera: Path = CameraOpt,
    detections: Path = typer.Option(..., "--detections", help="BOP/CNOS detection JSON, or a box CSV (image,obj_id,x,y,w,h,score)."),
    out: Path = typer.Option(..., "--out", help="Results file to write: a BOP results CSV (score in [0, 1]: the detection's score times the pose's fit), or JSON with --format json or a name ending in .json."),
    fmt: Optional[str] = FormatOpt,
    depth: Optional[Path] = typer.Option(None, "--depth", help="Folder of depth PNGs (same names as the images) for RGB-D."),
    viz: Optional[Path] = typer.Option(None, "--viz", help="Folder for a picture per image (each object: outline, box, axes, id, score) and, for several, an index.html."),
    hypotheses: Optional[int] = HypothesesOpt,
    iterations: int = IterationsOpt,
    backend: str = BackendOpt,
    checkpoint: Optional[Path] = CheckpointOpt,
    scorer: str = ScorerOpt,
    coarse_checkpoint: Optional[Path] = CoarseCheckpointOpt,
    coarse_search: int = CoarseSearchOpt,
    templates: bool = TemplatesOpt,
    refine_in_mask: bool = RefineInMaskOpt,
    mesh_units: str = UnitsOpt,
    device: str = DeviceOpt,
    workers: Optional[int] = typer.Option(None, "--workers", help="Processes on this machine, one thread each, that take a folder's images in turn (default: one image in this process; several on a CPU one per core, as many as the memory holds; 1 on a GPU)."),
) -> None:
    """Estimate the 6D pose of every detected object: coarse hypotheses, refinement, BOP CSV.

    Example: genflow estimate examples/lmo/rgb --meshes examples/lmo/models --camera examples/lmo/camera.json --detections examples/lmo/detections.json --out poses.csv --viz overlays/
    """
    from .pipeline import run_estimate, run_jobs
    from .workers import estimate_here

    fmt = _output_format(fmt, out)
    config = PipelineConfig.from_options(backend=backend, iterations=iterations, checkpoint=checkpoint, hypotheses=hypotheses, scorer=scorer,
                                         coarse_checkpoint=coarse_checkpoint, refine_in_mask=refine_in_mask, coarse_search=coarse_search,
                                         templates=templates, device=device)
    library = MeshLibrary(meshes, mesh_units)
    jobs = [j for j in prepare_jobs(images, camera, detections, library, depth) if j.detections]
    if workers == 1 or (workers is None and len(jobs) == 1):  # here, on every core's threads
        written = run_estimate(jobs, library, build_pose_estimator(config), out, viz, fmt=fmt)
    else:
        resolve_device(config.device)  # --device cuda where there is none: one line, before any worker starts
        check_checkpoints(config)
        written = run_jobs(jobs, library, "estimate", estimate_here(config, meshes, mesh_units, workers, viz), out, viz=viz, fmt=fmt)
    note(f"wrote {out}: {written} of {len(jobs)} images with detections")
    if written < len(jobs):
        raise typer.Exit(1)


@app.command()
def refine(
    images: Optional[Path] = typer.Argument(None, help="An image file or a folder of images (or use --dataset)."),
    init: Path = typer.Option(..., "--init", help="Initial poses as a BOP results CSV."),
    out: Path = typer.Option(..., "--out", help="Results file of the refined poses: a BOP results CSV (score in [0, 1]: the final render's alignment, edges and, with depth, depth agreement; time = wall seconds per image), or JSON with --format json or a name ending in .json."),
    fmt: Optional[str] = FormatOpt,
    meshes: Optional[Path] = typer.Option(None, "--meshes", help="Folder of meshes, or one BOP-named mesh file (default with --dataset: its models/)."),
    camera: Optional[Path] = typer.Option(None, "--camera", help="camera.json or scene_camera.json (image-folder mode)."),
    dataset: Optional[Path] = typer.Option(None, "--dataset", help="A BOP dataset folder instead of IMAGES."),
    split: Optional[str] = typer.Option(None, "--split", help="Dataset split folder (with --dataset; default test)."),
    depth: Optional[Path] = typer.Option(None, "--depth", help="Folder of depth PNGs, same names as the images (RGB-D)."),
    no_depth: bool = flag(False, "--no-depth", help="With --dataset: ignore the dataset's depth."),
    detections: Optional[Path] = typer.Option(None, "--detections", help="Detections with masks (BOP/CNOS JSON): each pose is refined within the mask of the detection of its object that its box overlaps most."),
    backend: str = RefineBackendOpt,
    iterations: int = IterationsOpt,
    checkpoint: Optional[Path] = CheckpointOpt,
    starts: int = typer.Option(StartsConfig.count, "--starts", help="Refine each pose from this many starts around it (the pose, 15-degree turns about the camera axes, 40 mm shifts in depth) and keep the best fitting (1 = the pose alone; each start costs a refinement; --backend classical refines the pose alone)."),
    viz: Optional[Path] = typer.Option(None, "--viz", help="Folder for a picture per image (each object: before filled, after outlined) and, for several, an index.html."),
    mesh_units: str = UnitsOpt,
    device: str = DeviceOpt,
) -> None:
    """Refine given initial poses with the render-and-compare loop (flow, weighted PnP; RGB-D adds depth alignment).

    Examples: genflow refine examples/lmo/rgb --meshes examples/lmo/models --camera examples/lmo/camera.json --init initial.csv --out refined.csv ;
    genflow refine --dataset lmo --init initial.csv --out refined.csv
    """
    from .pipeline import prepare_refine_dataset, prepare_refine_folder, run_refine

    _one_source("IMAGES", images, dataset, camera, depth, {"--split": (split is not None, "leave it out"),
                                                            "--no-depth": (no_depth, "leave out --depth instead")})
    fmt = _output_format(fmt, out)
    refiner = make_refiner(PipelineConfig.from_options(backend=backend, iterations=iterations, checkpoint=checkpoint, starts=starts, device=device))
    if dataset is not None:
        bop = BopDataset(dataset, split or "test")
        library = MeshLibrary(meshes or bop.models_dir(), mesh_units)
        jobs = prepare_refine_dataset(bop, init, library, use_depth=not no_depth, detections=detections)
    else:
        if meshes is None or camera is None:
            raise InputError(None, "IMAGES needs --meshes and --camera")
        if backend == "oracle":
            raise InputError(None, "the oracle backend needs ground truth: use it with --dataset")
        library = MeshLibrary(meshes, mesh_units)
        jobs = prepare_refine_folder(images, camera, init, library, depth, detections)
    written = run_refine(jobs, library, refiner, out, viz, fmt=fmt)
    note(f"wrote {out}: {written} of {len(jobs)} images refined")
    if written < len(jobs):
        raise typer.Exit(1)


@app.command("bop-csv")
def bop_csv(
    dataset_dir: Path = typer.Argument(..., help="A BOP dataset folder (camera.json, models/, test/...)."),
    detections: Path = typer.Option(..., "--detections", help="BOP/CNOS default-detection JSON."),
    out_dir: Path = typer.Option(..., "--out-dir", help="Folder for METHOD_DATASET-SPLIT.csv (.json with --format json)."),
    fmt: str = typer.Option(FORMAT, "--format", help=FORMAT_HELP + " The CSV resumes; a JSON file is written whole at the end, and a rerun onto it is refused."),
    split: str = typer.Option("test", "--split", help="Dataset split folder."),
    targets: Optional[Path] = typer.Option(None, "--targets", help="Targets file (default test_targets_bop19.json, or bop24 with --bop24)."),
    method: str = typer.Option("genflow", "--method", help="Method name in the file name (no underscores)."),
    dataset_name: Optional[str] = typer.Option(None, "--dataset-name", help="DATASET in the file name (default: the folder's name)."),
    bop24: bool = flag(False, "--bop24", help="BOP'24 mode: keep every detection's estimate."),
    depth: bool = flag(True, "--depth/--no-depth", help="Use the dataset's depth where it has it."),
    hypotheses: Optional[int] = HypothesesOpt,
    iterations: int = IterationsOpt,
    backend: str = BackendOpt,
    checkpoint: Optional[Path] = CheckpointOpt,
    scorer: str = ScorerOpt,
    coarse_checkpoint: Optional[Path] = CoarseCheckpointOpt,
    coarse_search: int = CoarseSearchOpt,
    templates: bool = TemplatesOpt,
    refine_in_mask: bool = RefineInMaskOpt,
    device: str = DeviceOpt,
    workers: Optional[int] = WorkersOpt,
    ray: bool = flag(False, "--ray", help=f"Process the images on a Ray cluster: RAY_ADDRESS's, else a local one for the run ({escape(RAY_EXTRA)})."),
    ray_workers: Optional[int] = typer.Option(None, "--ray-workers", help="With --ray: workers (default: as many as the cluster's CPUs, or GPUs, hold)."),
    ray_cpus: Optional[float] = typer.Option(None, "--ray-cpus", help=f"With --ray: CPUs (torch threads) per worker (default: {RAY_CPUS:g})."),
    ray_gpus: Optional[float] = typer.Option(None, "--ray-gpus", help="With --ray: GPUs per worker, a fraction shares one (default: 1 if the cluster has GPUs)."),
) -> None:
    """Run over every target image of a BOP dataset and write a challenge submission CSV (resumable).

    Example: genflow bop-csv ../lmo --detections cnos_lmo.json --out-dir submissions/
    """
    from .io.results import results_filename
    from .pipeline import prepare_bop_jobs, run_jobs
    from .workers import estimate_here

    bop = BopDataset(dataset_dir.resolve() if ray else dataset_dir, split)  # the workers may not share our folder
    check_format(fmt)
    name = Path(results_filename(method, str(dataset_name or Path(dataset_dir).resolve().name), split)).with_suffix(f".{fmt}")
    config = PipelineConfig.from_options(backend=backend, iterations=iterations, checkpoint=checkpoint, hypotheses=hypotheses,
                                         scorer=scorer, coarse_checkpoint=coarse_checkpoint, refine_in_mask=refine_in_mask,
                                         coarse_search=coarse_search, templates=templates, device=device)  # bad options: one line, before any worker starts
    if ray and workers is not None:
        raise InputError(None, "--workers is for a run on this machine: with --ray give --ray-workers")
    ray_options = {"--ray-workers": ray_workers, "--ray-cpus": ray_cpus, "--ray-gpus": ray_gpus}
    if not ray and (given := [name for name, value in ray_options.items() if value is not None]):
        raise InputError(None, f"{given[0]} needs --ray")
    check_checkpoints(config)
    library = MeshLibrary(bop.models_dir())
    if ray:  # its options checked before Ray starts or the results file is made
        results = estimate_on_ray(bop.models_dir(), DEFAULT_UNITS, config, ray_workers,  # each worker builds its own
                                  RAY_CPUS if ray_cpus is None else ray_cpus, ray_gpus)
    else:
        resolve_device(config.device)  # --device cuda where there is none: one line, before any work
        results = estimate_here(config, bop.models_dir(), DEFAULT_UNITS, workers)
    jobs = prepare_bop_jobs(bop, detections, library, targets, bop24, use_depth=depth)
    out = out_dir / name
    written = run_jobs(jobs, library, "estimate", results, out, resume=True, fmt=fmt)
    note(f"wrote {out}: {written} of {len(jobs)} images")
    if written < len(jobs):
        raise typer.Exit(1)


@app.command()
def render(
    image: Optional[Path] = typer.Argument(None, help="Image to draw the poses over as contours; without it the objects are rendered alone."),
    meshes: Path = MeshesOpt,
    camera: Path = CameraOpt,
    out: Path = typer.Option(..., "--out", help="PNG to write."),
    poses: Optional[Path] = typer.Option(None, "--poses", help="BOP results CSV: its rows for the image are drawn."),
    im_id: Optional[int] = typer.Option(None, "--im-id", help="Image id of the CSV rows to draw (default: the image's number)."),
    obj_id: Optional[int] = typer.Option(None, "--obj-id", help="Draw one object at --pose instead of a CSV."),
    pose: Optional[str] = typer.Option(None, "--pose", help='With --obj-id: "r11 r12 ... r33 tx ty tz" (row-major R, t in mm).'),
    mesh_units: str = UnitsOpt,
) -> None:
    """Draw meshes at given poses: as contours over an image, or rendered alone. A check of poses and of the renderer.

    Example: genflow render examples/lmo/rgb/000003.png --meshes examples/lmo/models --camera examples/lmo/camera.json --poses examples/lmo/poses_gt.csv --out overlay.png
    """
    path = draw_poses(image, MeshLibrary(meshes, mesh_units), camera, out, poses, im_id, obj_id, pose)
    note(f"wrote {path}", err=False)


@app.command("eval")
def eval_results(
    results: Path = typer.Argument(..., help="BOP results CSV (scene_id,im_id,obj_id,score,R,t,time)."),
    dataset: Path = typer.Option(..., "--dataset", help="BOP dataset folder (camera.json, models/, test/...)."),
    split: str = typer.Option("test", "--split", help="Dataset split folder."),
    targets: Optional[Path] = typer.Option(None, "--targets", help="Targets file (default: the dataset's test_targets_bop19.json)."),
    json_out: Optional[Path] = typer.Option(None, "--json", help="Also write the scores to this JSON file."),
    no_vsd: bool = flag(False, "--no-vsd", help="Skip VSD (it renders twice per estimate); AR is then labelled mean(MSSD, MSPD). Without it VSD is scored on the images with depth, and the AR says on how many."),
    only_present: bool = flag(False, "--only-present", help="Score only the target images the results have rows for (by default the others score 0, as in BOP, and a warning says so)."),
) -> None:
    """Score poses as the BOP toolkit does: VSD, MSSD, MSPD and AR (BOP'19), and BOP'24 mAP.

    Example: genflow eval genflow_lmo-test.csv --dataset ../lmo --json scores.json
    """
    from .eval.command import run_eval

    run_eval(results, dataset, split, targets, json_out, vsd=not no_vsd, only_present=only_present)


@app.command()
def synth(
    out_dir: Path = typer.Argument(..., help="Folder for the dataset (absent or empty)."),
    meshes: Optional[Path] = typer.Option(None, "--meshes", help="Mesh folder whose objects to use (BOP names or objects.json)."),
    procedural: Optional[int] = typer.Option(None, "--procedural", help="Procedural objects to make (default: 10 without --meshes, else 0)."),
    scenes: int = typer.Option(5, "--scenes", help="Scenes (object arrangements)."),
    images_per_scene: int = typer.Option(10, "--images-per-scene", help="Views of each scene."),
    objects_per_scene: int = typer.Option(6, "--objects-per-scene", help="Annotated objects per scene (one instance each)."),
    distractors: int = typer.Option(3, "--distractors", help="Unannotated procedural objects per scene."),
    seed: int = typer.Option(0, "--seed", help="Same seed and options, same files."),
    width: int = typer.Option(640, "--width"),
    height: int = typer.Option(480, "--height"),
    split: str = typer.Option("test", "--split", help="Split folder name (test, train_pbr, ...)."),
    sensor_effects: bool = flag(False, "--sensor-effects/--clean", help="Blur, noise, colour jitter, depth noise and holes."),
    sequence: bool = flag(False, "--sequence", help="Each scene's images are the frames, in order, of a camera moving smoothly around it (for `genflow track`)."),
    mesh_units: Optional[str] = typer.Option(None, "--mesh-units", help=f"Unit of the --meshes files: mm (BOP), cm or m (default: {DEFAULT_UNITS})."),
) -> None:
    """Make a synthetic BOP dataset: RGB-D images of objects on a plane with exact ground truth.

    Example: genflow synth out/synth --procedural 10 --scenes 5 --images-per-scene 10
    """
    from rich.progress import Progress

    from .synth.generate import SynthConfig, generate_dataset, prepare
    from .synth.sensor import SensorEffects

    config = SynthConfig(scenes, images_per_scene, objects_per_scene, distractors, width, height, split, seed,
                         SensorEffects() if sensor_effects else None, sequence=sequence)
    objects = prepare(out_dir, config, meshes, procedural if procedural is not None else (0 if meshes else 10), mesh_units)
    with Progress(console=stderr) as progress:
        task = progress.add_task("synth", total=scenes * images_per_scene)
        targets = generate_dataset(out_dir, objects, config, on_image=lambda: progress.advance(task))
    note(f"wrote {out_dir} ({scenes * images_per_scene} images, {len(targets)} targets)", err=False)


@app.command()
def track(
    frames: Optional[Path] = typer.Argument(None, help="A folder of images in name order, or a video file (or use --dataset)."),
    out: Path = typer.Option(..., "--out", help="BOP results CSV: a row per object and frame (im_id: the number in the frame's name, else its index; time: seconds for the frame)."),
    init: Optional[Path] = typer.Option(None, "--init", help="The poses in the first frame (BOP results CSV)."),
    detections: Optional[Path] = typer.Option(None, "--detections", help="Detections (BOP/CNOS JSON): the first frame's start the tracks when there is no --init, and a lost object is found again from its frame's detection."),
    meshes: Optional[Path] = typer.Option(None, "--meshes", help="Folder of meshes, or one BOP-named mesh file (default with --dataset: its models/)."),
    camera: Optional[Path] = typer.Option(None, "--camera", help="camera.json, or scene_camera.json keyed by frame number."),
    depth: Optional[Path] = typer.Option(None, "--depth", help="Folder of depth PNGs named as the frames (RGB-D)."),
    dataset: Optional[Path] = typer.Option(None, "--dataset", help="A BOP dataset whose scene --scene is the sequence."),
    scene: Optional[int] = typer.Option(None, "--scene", help="With --dataset: the scene to track through (default 0)."),
    no_depth: bool = flag(False, "--no-depth", help="With --dataset: ignore the dataset's depth."),
    iterations: int = typer.Option(TRACK_ITERATIONS, "--iterations", help="Outer refinement iterations per frame."),
    lost_certainty: float = typer.Option(LOST_CERTAINTY, "--lost-certainty", help="An object whose mean certainty over its render falls below this is lost (held, then found again)."),
    backend: str = BackendOpt,
    checkpoint: Optional[Path] = CheckpointOpt,
    hypotheses: Optional[int] = HypothesesOpt,
    coarse_search: int = CoarseSearchOpt,
    templates: bool = TemplatesOpt,
    viz: Optional[Path] = typer.Option(None, "--viz", help="Folder for a picture of each frame's poses."),
    video: Optional[Path] = typer.Option(None, "--video", help="An .mp4 of the frames with their poses."),
    mesh_units: str = UnitsOpt,
    device: str = DeviceOpt,
) -> None:
    """Follow objects through a video or an image sequence: each frame refines the last poses (constant-velocity prediction, one start, few iterations).

    With --detections, --hypotheses and --coarse-search set the estimate pipeline that starts the tracks and finds lost objects.

    Example: genflow track frames/ --meshes models/ --camera camera.json --init first.csv --out tracked.csv --video tracked.mp4
    """
    import time

    from .io.detections import load_detections, usable_detections
    import json

    from .io.outputs import check_output_file, check_output_folder, check_outside, scene_folder, write_atomic
    from .io.results import PoseEstimate, write_results
    from .pipeline import image_names_path
    from .track import Overlays, Tracker, TrackConfig, dataset_frames, first_frame_poses, folder_frames, read_init, scene_of
    from .track import number_in as _frame_number

    _one_source("FRAMES", frames, dataset, camera, depth, {"--scene": (scene is not None, "the --init rows give the scene"),
                                                            "--no-depth": (no_depth, "leave out --depth instead")})
    scene = 0 if scene is None else scene
    if init is None and detections is None:
        raise InputError(None, "give --init (the first frame's poses) or --detections (to estimate them)")
    if iterations < 1 or not 0 <= lost_certainty <= 1:
        raise InputError(None, "--iterations must be at least 1 and --lost-certainty within 0..1")
    if backend == "oracle":
        raise InputError(None, "the oracle backend needs ground truth: it is for `genflow refine --dataset` only")
    rows_in = read_init(init, scene if dataset is not None else None) if init is not None else None
    if dataset is not None:
        bop = BopDataset(dataset)
        library = MeshLibrary(meshes or bop.models_dir(), mesh_units)
        sequence, scene_id, inputs = dataset_frames(bop, scene, use_depth=not no_depth), scene, [dataset]
    else:
        if meshes is None or camera is None:
            raise InputError(None, "FRAMES needs --meshes and --camera")
        library = MeshLibrary(meshes, mesh_units)
        sequence, scene_id, inputs = folder_frames(frames, camera, depth), scene_of(rows_in or []), [frames, camera, depth]
    files = {"an input": [*inputs, init, detections, *library.input_files]}
    check_output_file(out, files, (".csv",))
    check_output_file(image_names_path(out), files)
    if viz is not None:
        check_outside(viz, [frames, depth, *library.folders], [dataset, scene_folder(camera, frames)])
        check_output_folder(viz)
    if video is not None:
        check_output_file(video, {"an input": inputs}, (".mp4",))
    by_image = {}
    if detections is not None:
        for det in load_detections(detections):  # a frame's: those naming its file, else its number
            by_image.setdefault(det.image if det.image is not None else det.im_id, []).append(det)
    estimator = (build_pose_estimator(PipelineConfig.from_options(backend=backend, checkpoint=checkpoint, hypotheses=hypotheses,
                                                                  coarse_search=coarse_search, templates=templates, device=device))
                 if detections is not None else None)
    refiner = make_refiner(PipelineConfig.from_options(backend=backend, iterations=iterations, checkpoint=checkpoint, starts=1, device=device))
    tracker = Tracker(refiner, library, TrackConfig(iterations, lost_certainty), estimator)
    overlays = Overlays(viz, video, {"an input": [*inputs, init, detections]})
    rows, names, started, objects, lost = [], [], time.perf_counter(), 0, 0
    try:
        for frame in sequence:
            tick = time.perf_counter()
            mine = by_image.get(frame.name, []) + by_image.get(frame.im_id, [])
            frame_detections = usable_detections(mine, frame.rgb.shape[1], frame.rgb.shape[0])
            if frame.index == 0:
                if rows_in is not None:
                    tracker.start(first_frame_poses(init, rows_in, frame.im_id))
                else:
                    found = estimator.estimate(frame.rgb, frame.K, frame_detections, library, frame.depth)
                    tracker.start([(p.detection.obj_id, p.pose) for p in found])
                if not tracker.tracks:
                    raise InputError(init or detections, f"no object to track in the first frame ({frame.name})")
            tracked = tracker.step(frame, frame_detections)
            for track_state, t in zip(tracker.tracks, tracked):
                if t.lost and track_state.lost == 1:
                    log.warning("frame %s: obj_id %d lost (certainty %.2f); held at its last pose", frame.name, t.obj_id, t.score)
                elif t.recovered:
                    log.info("frame %s: obj_id %d found again from its detection", frame.name, t.obj_id)
            names.append({"scene_id": scene_id, "im_id": frame.im_id, "file_name": frame.name})
            seconds = time.perf_counter() - tick
            rows += [PoseEstimate(scene_id, frame.im_id, t.obj_id, t.score, t.pose[:3, :3], t.pose[:3, 3], seconds) for t in tracked]
            objects, lost = objects + len(tracked), lost + sum(t.lost for t in tracked)
            overlays.add(frame, [library.get(t.obj_id) for t in tracked], tracked)
    finally:
        overlays.close()
        if rows:
            write_results(out, rows)
        if any(_frame_number(n["file_name"]) is None for n in names):  # which frame each im_id is
            write_atomic(image_names_path(out), json.dumps(names, indent=1) + "\n")
    elapsed = time.perf_counter() - started
    n = len({r.im_id for r in rows})
    note(f"wrote {out}: {n} frames, {objects} object-frames ({lost} lost), {n / max(elapsed, 1e-9):.2f} frames/s, "
         f"{elapsed / max(objects, 1):.3f} s per object and frame")
    if getattr(sequence, "skipped", 0):  # a folder's or a dataset's frames that could not be read, each reported (a video's stop the run)
        raise typer.Exit(1)


train_app = typer.Typer(help="Train genflow's networks on synthetic data it makes itself.", no_args_is_help=True)
app.add_typer(train_app, name="train")


@train_app.command("refiner")
def train_refiner_command(
    out: Path = typer.Option(..., "--out", help="Checkpoint to write (NAME.pt; NAME.train.pt and NAME.log.jsonl beside it)."),
    steps: int = typer.Option(TrainConfig.steps, "--steps", help="Total optimizer steps (a resumed run goes on to this many)."),
    batch: int = typer.Option(TrainConfig.batch, "--batch", help="Samples per step and process."),
    lr: float = typer.Option(TrainConfig.lr, "--lr", help="Peak learning rate (AdamW)."),
    preset: Optional[str] = typer.Option(TrainConfig.preset, "--preset", help="Network size of a new run: small (128 px crops, for CPUs; the default) or default (256 px). A resumed or --from run keeps its checkpoint's."),
    resume: bool = flag(False, "--resume", help="Go on from NAME.train.pt."),
    start_from: Optional[Path] = typer.Option(None, "--from", help="Start from this network checkpoint (e.g. the shipped one) instead of ImageNet."),
    device: str = typer.Option(DEFAULT_DEVICE, "--device", help="cpu, cuda, cuda:N or auto."),
    workers: int = typer.Option(TrainConfig.workers, "--workers", help="Processes making samples."),
    objects: int = typer.Option(TrainConfig.objects, "--objects", help="Procedural training objects."),
    without: str = typer.Option(TrainConfig.without, "--without", help=WITHOUT_HELP),
    seed: int = typer.Option(TrainConfig.seed, "--seed"),
    val_every: int = typer.Option(TrainConfig.val_every, "--val-every", help="Steps between validations (and checkpoints)."),
    val_size: int = typer.Option(TrainConfig.val_size, "--val-size", help="Validation samples (held-out procedural objects)."),
    checkpoint_every: int = typer.Option(TrainConfig.checkpoint_every, "--checkpoint-every"),
    max_minutes: float = typer.Option(TrainConfig.max_minutes, "--max-minutes", help="Stop, checkpointed, after this many minutes of wall time (0: run to --steps)."),
    pose_start: int = typer.Option(TrainConfig.pose_start, "--pose-start", help="Steps before the pose loss ramps in (over as many again)."),
    mask_band: Optional[int] = typer.Option(None, "--mask-band", help="Train the network to see a detection's crop blanked outside its mask grown by this many px (kept in its checkpoint; default: the checkpoint's, else 0)."),
) -> None:
    """Train the GenFlow refiner; runs under torchrun for several processes or GPUs.

    Example: genflow train refiner --out out/genflow.pt --steps 20000
    """
    from .synth.world import World
    from .train.refiner import train_refiner

    if min(steps, batch, val_size, val_every, checkpoint_every) < 1 or workers < 0:
        raise InputError(None, "--steps, --batch, --val-size, --val-every and --checkpoint-every must be at least 1, --workers at least 0")
    config = TrainConfig(steps=steps, batch=batch, lr=lr, preset=preset, objects=objects, seed=seed, without=without, workers=workers,
                         val_every=val_every, val_size=val_size, checkpoint_every=checkpoint_every, pose_start=pose_start,
                         max_minutes=max_minutes, mask_band=mask_band)
    if resume and start_from is not None:
        raise InputError(start_from, "--from starts a new run; --resume goes on with one: give one of them")
    if mask_band is not None and mask_band < 0:
        raise InputError(None, "--mask-band must be at least 0")
    World.without(without)  # a bad feature name: one line before anything starts
    scores = train_refiner(out, config, resume=resume, device=device, console=stderr, start_from=start_from)
    note(f"wrote {out}: " + "  ".join(f"{k} {v:.3f}" for k, v in scores.items()), err=False)


@train_app.command("coarse")
def train_coarse_command(
    out: Path = typer.Option(..., "--out", help="Checkpoint to write (NAME.pt; NAME.train.pt and NAME.log.jsonl beside it)."),
    steps: int = typer.Option(CoarseTrainConfig.steps, "--steps", help="Total optimizer steps (a resumed run goes on to this many)."),
    batch: int = typer.Option(CoarseTrainConfig.batch, "--batch", help="Detections per step and process."),
    hypotheses: int = typer.Option(CoarseTrainConfig.hypotheses, "--hypotheses", help="Labelled hypotheses per detection (half positive)."),
    lr: float = typer.Option(CoarseTrainConfig.lr, "--lr", help="Peak learning rate (AdamW)."),
    blocks: Optional[int] = typer.Option(CoarseTrainConfig.blocks, "--blocks", help="EfficientNet-Lite0 blocks kept by a new run (default 16: all, the paper-size model; fewer: faster on CPUs). A resumed or --from run keeps its checkpoint's."),
    input_size: Optional[int] = typer.Option(CoarseTrainConfig.input_size, "--input-size", help="Crop and render side in pixels (default 224, the paper's; with --from, the checkpoint's unless given; a resumed run keeps its own)."),
    resume: bool = flag(False, "--resume", help="Go on from NAME.train.pt."),
    start_from: Optional[Path] = typer.Option(None, "--from", help="Start from this coarse checkpoint instead of ImageNet."),
    device: str = typer.Option(DEFAULT_DEVICE, "--device", help="cpu, cuda, cuda:N or auto."),
    workers: int = typer.Option(CoarseTrainConfig.workers, "--workers", help="Processes making samples."),
    objects: int = typer.Option(CoarseTrainConfig.objects, "--objects", help="Procedural training objects."),
    without: str = typer.Option(CoarseTrainConfig.without, "--without", help=WITHOUT_HELP),
    seed: int = typer.Option(CoarseTrainConfig.seed, "--seed"),
    val_every: int = typer.Option(CoarseTrainConfig.val_every, "--val-every", help="Steps between validations (and checkpoints)."),
    val_size: int = typer.Option(CoarseTrainConfig.val_size, "--val-size", help="Validation detections (held-out procedural objects), each ranked over its 2M hypotheses."),
    checkpoint_every: int = typer.Option(CoarseTrainConfig.checkpoint_every, "--checkpoint-every"),
    max_minutes: float = typer.Option(CoarseTrainConfig.max_minutes, "--max-minutes", help="Stop, checkpointed, after this many minutes of wall time (0: run to --steps)."),
) -> None:
    """Train the coarse model (is this hypothesis within the refiner's reach?); runs under torchrun for several processes or GPUs.

    Example: genflow train coarse --out out/coarse.pt --steps 20000
    """
    from .synth.world import World
    from .train.coarse import train_coarse

    if min(steps, batch, val_size, val_every, checkpoint_every) < 1 or workers < 0:
        raise InputError(None, "--steps, --batch, --val-size, --val-every and --checkpoint-every must be at least 1, --workers at least 0")
    if resume and start_from is not None:
        raise InputError(start_from, "--from starts a new run; --resume goes on with one: give one of them")
    config = CoarseTrainConfig(steps=steps, batch=batch, hypotheses=hypotheses, lr=lr, blocks=blocks, input_size=input_size,
                               objects=objects, seed=seed, without=without, workers=workers, val_every=val_every, val_size=val_size,
                               checkpoint_every=checkpoint_every, max_minutes=max_minutes)
    World.without(without)  # a bad feature name: one line before anything starts
    scores = train_coarse(out, config, resume=resume, device=device, console=stderr, start_from=start_from)
    note(f"wrote {out}: " + "  ".join(f"{k} {v:.3f}" for k, v in scores.items()), err=False)


GROUP_FLAGS = ("-v", "--verbose", "-q", "--quiet")


def group_flags_first(args: list[str]) -> list[str]:
    """`-v` and `-q` where a user puts them: the flags belong to the command group, so those given
    after the subcommand (`genflow render ... -v`) are moved in front of it."""
    later = list(dict.fromkeys(a for a in args[1:] if a in GROUP_FLAGS))
    return later + [a for k, a in enumerate(args) if k == 0 or a not in GROUP_FLAGS] if later else args


def main() -> None:
    """Console-script entry point: bad input (and a file the system will not read or write) becomes
    one line and exit code 2; Ctrl-C one line saying what was kept, and exit code 130 (128 + SIGINT),
    as shells report a command stopped by it. FFmpeg, which OpenCV reads videos with, says nothing
    of its own (its "moov atom not found" beside genflow's line about the same damaged video)."""
    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")  # AV_LOG_QUIET, read when OpenCV first opens a video
    try:
        app(args=group_flags_first(sys.argv[1:]))
    except InputError as exc:
        typer.echo(f"genflow: error: {exc}", err=True)
        sys.exit(EXIT_INPUT_ERROR)
    except OSError as exc:
        where = f"{exc.filename}: " if exc.filename else ""
        typer.echo(f"genflow: error: {where}{exc.strerror or exc}", err=True)
        sys.exit(EXIT_INPUT_ERROR)
    except Interrupted as exc:
        typer.echo(f"genflow: interrupted{': ' + str(exc) if str(exc) else ''}", err=True)
        sys.exit(EXIT_INTERRUPTED)
