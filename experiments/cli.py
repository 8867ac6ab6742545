"""The `ofjax` command: run evaluations, export and render worlds, benchmark the simulator."""
from __future__ import annotations

import argparse
import contextlib
import io
import os
import sys

# The parser is built from plain modules only (names read from the data files: configs, splits,
# prompt sets; constants: methods, VLM kinds): `ofjax ... --help` and a bad flag answer without
# loading JAX or the simulator, which each command's handler imports itself.
from experiments import frontiernet_cli, pointnav_cli
from experiments.eval import configs, methods
from experiments.studies import paper_report, prompt_study
from experiments.cli_args import (RUN_FLAGS_SHARED, _positive, add_run_flags, add_split_flag,
                                  experiment, given_flags, new_run_dir, parse_pose,
                                  parse_resolution, run_config_kwargs)
from experiments.errors import CommandFailed, UsageError
from sims.vlm_kinds import VLM_KINDS
from ofjax.prompts import available_prompt_sets


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="ofjax", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)

    run = sub.add_parser("run", help="evaluate OpenFrontier on procedural houses")
    run.set_defaults(parser=run)  # which flags were given: see given_flags
    run.add_argument("--config", default="",
                     help="a config file (TOML), or a name from experiments/eval/configs: "
                          f"{', '.join(configs.available())}; flags given beside it win")
    run.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                     help="override any config field, after the flags: run.episodes=100, "
                          "manager.tau_merge=2.0, or a bare field name that one section has: "
                          "tau_merge=2.0 (repeatable)")
    add_run_flags(run)
    run.add_argument("--out", default=None,
                     help="the run folder (default: a new runs/run-YYYYMMDD-HHMMSS); one that "
                          "already holds a run is refused without --resume")
    run.add_argument("--resume", action="store_true",
                     help="continue the killed or finished run in --out (same flags) from its "
                          "last finished batch; the results equal an uninterrupted run's")
    run.add_argument("--vlm", default="oracle",
                     help=f"simulated VLM: one of {', '.join(VLM_KINDS)}, or several "
                          "comma-separated to run the same episodes under each side by side; "
                          "or a real one: openai (--vlm-url, --vlm-model) or hf (--vlm-model "
                          "PATH, a local transformers model; pip install 'ofjax[hf]')")
    run.add_argument("--method", default="openfrontier",
                     help="the method, or several comma-separated to run them side by side on "
                          "the same episodes: "
                          f"{', '.join(methods.METHODS)}")
    run.add_argument("--agent", default="",
                     help="MODULE:FACTORY (or FILE.py:FACTORY): run your own agent instead of a "
                          "method, FACTORY(env) returning an object with init(key, obs) and "
                          "act(state, obs) -> (state, action) (README: your own agent)")
    run.add_argument("--vlm-url", default="",
                     help="OpenAI-compatible server root, e.g. http://localhost:8000/v1 (vLLM, "
                          "SGLang, Ollama, llama.cpp); the API key comes from $OPENAI_API_KEY")
    run.add_argument("--vlm-model", default="", help="model name (openai) or directory (hf)")
    run.add_argument("--vlm-mode", default="lockstep", choices=("lockstep", "overlapped"),
                     help="lockstep: each step waits for its answers (reproducible); "
                          "overlapped: episodes go on and merge answers when they arrive")
    run.add_argument("--prompt-set", default="paper",
                     help="prompt set (ofjax/prompt_sets/*.json): "
                          f"{', '.join(available_prompt_sets())}")
    run.add_argument("--vlm-concurrency", type=_positive, default=64,
                     help="queries in flight at once (hf: batch size)")
    run.add_argument("--vlm-cache", default="~/.cache/ofjax/vlm",
                     help="answer cache shared across runs ('' for none)")
    run.add_argument("--vlm-timeout", type=float, default=120.0, help="s per query attempt")
    run.add_argument("--vlm-history", type=int, default=0,
                     help="past keyframes sent with each frontier query (the paper's "
                          "history-augmented variant; use --prompt-set paper_history)")
    run.add_argument("--vlm-service", action="store_true",
                     help="ask a simulated VLM through the VLM service (queue, set-of-marks "
                          "images, answer parsing) instead of inside the compiled loop")
    run.add_argument("--vlm-extra-body", default="", metavar="JSON",
                     help="openai: a JSON object merged into every request body, e.g. "
                          "'{\"top_k\": 20}' (part of the cache key: no secrets)")
    run.add_argument("--vlm-max-failure-share", type=float, default=0.05, metavar="SHARE",
                     help="stop the run (finished episodes kept; --resume goes on) once more "
                          "than this share of the VLM queries failed after retries, counted "
                          "once 20 have ended (run.vlm_failure_min_queries); 1: never")
    run.add_argument("--vlm-cache-gb", type=float, default=1.0,
                     help="bound of the answer cache; the least recently used answers go")
    run.add_argument("--controller", default="map", choices=("map", "pointnav"),
                     help="point-goal controller: map (occupancy grid + shortest path) or "
                          "pointnav (the learned PointNav policy in --weights)")
    run.add_argument("--weights", default="",
                     help="pointnav weights folder (ofjax pointnav convert / train; default: "
                          "the policy trained here, policies/weights/pointnav_mjx)")
    run.add_argument("--pointnav-sample", action="store_true",
                     help="pointnav: draw actions from the policy's distribution (as "
                          "habitat-baselines evaluates) instead of its argmax (as VLFM drives)")
    run.add_argument("--frontiers", default="geometric", choices=("geometric", "learned"),
                     help="frontier detector: geometric (depth edges against the floor) or "
                          "learned (FrontierNet in --frontier-weights)")
    run.add_argument("--frontier-weights", default="",
                     help="FrontierNet weights folder (ofjax frontiernet convert)")
    add_split_flag(run)
    run.add_argument("--categories", default="", help="comma-separated goal categories")
    run.add_argument("--goal-context", type=float, default=0.0,
                     help="share of goals with a relation: 'plant in the bathroom', 'chair near "
                          "a tv monitor', 'the red sofa' (success counts only those instances)")
    run.add_argument("--context-twins", action="store_true",
                     help="also run each goal with a relation told only its category ('plant' "
                          "for 'plant in the bathroom'), scored against the same instances: "
                          "rows say told=goal or told=category")
    run.add_argument("--batch", type=_positive, default=None,
                     help="episodes in the device batch at once (default: all, at most 1024; "
                          "on a CPU 2, where a slot costs time); more stream through its slots")
    run.add_argument("--plots", type=int, default=4, help="trajectory pictures to write")
    run.add_argument("--no-progress", action="store_true")
    run.add_argument("--scene", default="",
                     help="a mesh scene (GLB / glTF / OBJ, habitat's y-up frame) to run the "
                          "episodes of --episodes-file on instead of procedural houses "
                          "(--split is then unused, --episodes caps the count)")
    run.add_argument("--semantics", default="",
                     help="the scene's object annotation JSON (format: sims/mesh_scene.py); "
                          "without it --scene is a scan in HM3D's layout (NAME.semantic.glb "
                          "and NAME.semantic.txt beside NAME.basis.glb)")
    run.add_argument("--scenes-dir", default="",
                     help="scans in HM3D's layout under this folder: each episode of "
                          "--episodes-file runs in the scan its scene_id names (joined to the "
                          "folder as habitat does, or a shorter tail of it), all in one batch")
    run.add_argument("--episodes-file", default="",
                     help="habitat ObjectNav episodes (.json.gz) for --scene or --scenes-dir")
    run.add_argument("--num-processes", type=_positive, default=None,
                     help="one run over N processes (hosts; jax.distributed): start all N with "
                          "the same flags and --out, each with its --process-id")
    run.add_argument("--process-id", type=int, default=None, help="this process, 0..N-1")
    run.add_argument("--coordinator", default="",
                     help="HOST:PORT of process 0, where the processes meet")

    sw = sub.add_parser("sweep", help="a grid of config values on the same episodes: "
                                      "thresholds, methods and VLMs side by side in one program")
    sw.set_defaults(parser=sw)
    sw.add_argument("config", help="a config file or a name from experiments/eval/configs: "
                                   f"{', '.join(configs.available())}")
    sw.add_argument("--grid", action="append", default=[], metavar="SECTION.FIELD=V1,V2,...",
                    help="a field and its values (repeatable; a bare field name that one "
                         "section has will do: tau_merge=1,2): manager.* thresholds, "
                         "run.method and run.vlm run side by side; other run.* fields get one "
                         "run (and compile) per value")
    sw.add_argument("--listed", action="store_true",
                    help="the i-th values of all fields together, instead of every combination")
    sw.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                    help="override a config field for the whole sweep, after the flags "
                         "(repeatable)")
    add_run_flags(sw)
    sw.add_argument("--out", default=None, help="the sweep folder (default: a new "
                                                "runs/sweep-YYYYMMDD-HHMMSS)")
    sw.add_argument("--resume", action="store_true", help="continue the sweep in --out")
    sw.add_argument("--no-compare", action="store_true",
                    help="skip running each point alone to measure the side-by-side speed-up")
    sw.add_argument("--no-progress", action="store_true")

    world = sub.add_parser("world", help="export or render a procedural house; split gallery "
                                         "and statistics")
    wsub = world.add_subparsers(dest="world_command", required=True)
    exp = wsub.add_parser("export", help="scene.xml, world.json, navgrid.npz, episodes")
    exp.add_argument("--seed", type=int, required=True)
    exp.add_argument("--out", required=True)
    exp.add_argument("--mesh", action="store_true",
                     help="also the house as a scan in HM3D's layout: NAME.basis.glb (Z-up), "
                          "NAME.semantic.glb and NAME.semantic.txt (sims/scan.py)")
    exp.add_argument("--max-edge", type=float, default=0.0,
                     help="--mesh: split triangles until no edge is longer than this, m (a "
                          "scan's triangle sizes; 0: 12 triangles a box)")
    exp.add_argument("--storeys", type=int, default=1,
                     help="--mesh: a scan of this many storeys, houses 0, 1, ... of (split, "
                          "seed) stacked, with every storey's episodes on its own floor")
    add_split_flag(exp, help="the house is house 0 of (split, seed), as in `ofjax run`; ")
    ren = wsub.add_parser("render", help="depth.npy, rgb.png, semantic.npy at a pose")
    ren.add_argument("--seed", type=int, help="a procedural house of --split")
    ren.add_argument("--scene", default="",
                     help="a scan or mesh file (HM3D's NAME.basis.glb with NAME.semantic.glb "
                          "and NAME.semantic.txt beside it, any .glb / .obj)")
    ren.add_argument("--pose", required=True,
                     help="--seed: X,Y,YAW in the MuJoCo frame (m, m, rad); --scene: X,Y,Z,YAW, "
                          "the camera in habitat's frame of the scene (+Y up, m) and its yaw "
                          "about +Y (0 looks along -Z, increasing turns left), rad")
    ren.add_argument("--up", choices=("auto", "y", "z"), default="auto",
                     help="--scene: the file's up axis (auto: z for *.basis.glb, y otherwise)")
    ren.add_argument("--max-depth", type=float, default=100.0,
                     help="--scene: m beyond which a pixel reads 0")
    ren.add_argument("--out", required=True)
    ren.add_argument("--resolution", default="640x480")
    ren.add_argument("--hfov", type=float, default=79.0)
    add_split_flag(ren)
    gal = wsub.add_parser("gallery", help="rooms.png and objects.png: a view per room type "
                                          "and per object category")
    gal.add_argument("--out", required=True)
    add_split_flag(gal)
    gal.add_argument("--resolution", default="320x240", help="WxH of each tile")
    gal.add_argument("--max-houses", type=_positive, default=40)
    st = wsub.add_parser("stats", help="a split's houses and episodes: geodesic distances, "
                                       "rooms, categories")
    add_split_flag(st)
    st.add_argument("--houses", type=_positive, default=16)
    st.add_argument("--seed", type=int, default=0)

    bench = sub.add_parser("bench", help="throughput benchmarks")
    bsub = bench.add_subparsers(dest="bench_command", required=True)
    sim = bsub.add_parser("sim", help="env-steps/s and rays/s across batch sizes")
    sim.add_argument("--batch-sizes", default="1,4,16")
    sim.add_argument("--resolution", default="160x120")
    sim.add_argument("--repeats", type=_positive, default=5)
    sim.add_argument("--paths", default="cand,all,ref",
                     help="renderers to time: cand (candidate boxes), all (every box), "
                          "ref (mjx.ray)")
    sim.add_argument("--block", type=_positive, default=16, help="candidates per loop step")
    sim.add_argument("--sector", type=_positive, default=8,
                     help="image columns sharing one candidate list")
    sim.add_argument("--distinct", type=_positive, default=4096,
                     help="distinct houses; larger batches repeat them")
    mesh = bsub.add_parser("mesh", help="frames/s and rays/s of the mesh renderers (BVH, "
                                        "brute force, the box renderer) side by side")
    mesh.add_argument("--scene", default="", help="a mesh file (.glb/.obj); default: a "
                                                  "procedural house of --split as triangles")
    mesh.add_argument("--semantics", default="", help="the scene's annotation file")
    add_split_flag(mesh)
    mesh.add_argument("--seed", type=int, default=0, help="the procedural house")
    mesh.add_argument("--max-edge", type=float, default=0.0,
                      help="split the house's triangles until no edge is longer than this, m "
                           "(scan-sized meshes; 0: 12 triangles a box)")
    mesh.add_argument("--batch-sizes", default="1,16")
    mesh.add_argument("--resolution", default="160x120")
    mesh.add_argument("--repeats", type=_positive, default=3)
    mesh.add_argument("--paths", default="bvh,brute,box")
    pointnav_cli.add_parser(sub)
    frontiernet_cli.add_parser(sub)
    paper_report.add_parser(sub)
    prompt_study.add_parser(sub)
    return p


def _cmd_run(args):
    from experiments.eval import distributed, runner, vlm_loop
    from ofjax.serving.query import ServiceUnusable

    if args.resume and args.out is None:
        raise UsageError("--resume needs the --out of the run to continue")
    try:
        distributed.check_flags(args.num_processes, args.process_id, args.coordinator)
        if args.num_processes and args.num_processes > 1 and args.out is None:
            raise ValueError("--num-processes needs an --out that all processes share")
        if args.num_processes:  # before anything uses JAX
            distributed.initialize(args.coordinator, args.num_processes, args.process_id)
    except ValueError as e:
        raise UsageError(str(e)) from None
    try:
        kwargs = run_config_kwargs(args, given_flags(args.parser, args.argv[1:]))
        cfg = runner.RunConfig(**kwargs, out=args.out or new_run_dir())
        # a bad scene, annotation or episode file is bad input: fail before compiling
        inputs = runner.scene_inputs(cfg) if cfg.on_scans else None
        if (args.num_processes or 1) > 1 and cfg.external:
            raise ValueError(f"--num-processes runs the simulated VLMs inside the loop; not "
                             f"--vlm {cfg.vlm[0]}{' --vlm-service' * cfg.vlm_service}")
    except ValueError as e:
        raise UsageError(str(e)) from None
    try:
        if cfg.agent:
            from experiments.eval import agent_run
            try:
                agent_run.run(cfg, resume=args.resume)
            except ValueError as e:  # the agent cannot be loaded, or a bad run folder
                raise UsageError(str(e)) from None
        else:
            runner.run(cfg, inputs, resume=args.resume)
    except (runner.RunFolderError, ServiceUnusable) as e:
        raise UsageError(str(e)) from None
    except vlm_loop.TooManyFailures as e:
        if not os.path.exists(os.path.join(cfg.out, "config.json")):  # no episode had ended
            raise CommandFailed(f"{e}. Stopped before any episode ended; nothing was kept"
                                ) from None
        raise CommandFailed(f"{e}. Stopped: {cfg.out} keeps the episodes that finished; once "
                            f"the server answers, continue with --resume --out {cfg.out}"
                            ) from None


def _cmd_sweep(args):
    from experiments.eval import sweep
    if args.resume and args.out is None:
        raise UsageError("--resume needs the --out of the sweep to continue")
    try:
        exp = experiment(args, RUN_FLAGS_SHARED, given_flags(args.parser, args.argv[1:]))
        fields = sweep.parse_grid(args.grid)
        sweep.sweep(exp, fields, args.out or new_run_dir(kind="sweep"), listed=args.listed,
                    compare=not args.no_compare, progress=not args.no_progress,
                    resume=args.resume)
    except ValueError as e:  # RunFolderError too
        raise UsageError(str(e)) from None


def _cmd_world(args):
    if args.world_command == "export":
        if args.max_edge < 0 or (args.max_edge and not args.mesh):
            raise UsageError("--max-edge is a length in m >= 0, for --mesh")
        if args.storeys < 1 or (args.storeys > 1 and not args.mesh):
            raise UsageError("--storeys is a count >= 1, for --mesh")
        if args.mesh:
            from sims.scan import export_scan
            paths = export_scan(args.seed, args.out, split=args.split, max_edge=args.max_edge,
                                storeys=args.storeys)
        else:
            from sims.export import export_world
            paths = export_world(args.seed, args.out, split=args.split)
        for path in paths.values():
            print(path)
        return
    if args.world_command == "stats":
        from experiments.studies.split_stats import format_stats, split_stats
        print(format_stats(split_stats(args.split, args.houses, args.seed)))
        return
    if args.world_command == "gallery":
        from experiments.studies.gallery import gallery
        width, height = parse_resolution(args.resolution)
        found = gallery(args.out, width, height, args.split, max_houses=args.max_houses)
        missing = [n for n, v in found.items() if v == 0]
        print(f"wrote {args.out}/rooms.png and {args.out}/objects.png"
              + (f"; no view found of: {', '.join(missing)}" if missing else ""))
        return
    from experiments.studies.world_render import render_scan_to_files, render_to_files
    width, height = parse_resolution(args.resolution)
    if not 1.0 <= args.hfov <= 170.0:
        raise UsageError(f"bad --hfov {args.hfov}: expected degrees in [1, 170]")
    if (args.seed is None) == (not args.scene):
        raise UsageError("world render takes --seed (a procedural house) or --scene (a file)")
    if args.scene:
        try:
            pose = tuple(float(v) for v in args.pose.split(","))
        except ValueError:
            pose = ()
        if len(pose) != 4:
            raise UsageError(f"bad --pose {args.pose!r}: a scene takes X,Y,Z,YAW (habitat's "
                             f"frame, m, rad)")
        try:
            paths = render_scan_to_files(args.scene, pose, args.out, width, height, args.hfov,
                                         args.up, args.max_depth)
        except ValueError as e:
            raise UsageError(str(e)) from None
    else:
        paths = render_to_files(args.seed, parse_pose(args.pose), args.out, width, height,
                                args.hfov, split=args.split)
    for path in paths:
        print(path)


def _sizes_and_paths(args, known: tuple) -> tuple[tuple, tuple]:
    """A bench command's --batch-sizes and --paths (names from ``known``), or UsageError."""
    try:
        sizes = tuple(int(v) for v in args.batch_sizes.split(","))
    except ValueError:
        raise UsageError(f"bad --batch-sizes {args.batch_sizes!r}: expected e.g. 1,16,256")
    paths = tuple(p for p in args.paths.split(",") if p)
    if not paths or set(paths) - set(known):
        raise UsageError(f"bad --paths {args.paths!r}: expected names from {','.join(known)}")
    return sizes, paths


def _cmd_bench(args):
    if args.bench_command == "mesh":
        return _cmd_bench_mesh(args)
    from experiments.bench import bench_sim
    sizes, paths = _sizes_and_paths(args, bench_sim.PATHS)
    width, height = parse_resolution(args.resolution)
    rows = bench_sim.bench_sim(sizes, width, height, args.repeats, paths=paths, block=args.block,
                               sector=args.sector, distinct=args.distinct)
    print(bench_sim.format_table(rows))


def _cmd_bench_mesh(args):
    from experiments.bench import bench_mesh
    from sims.render import Camera
    sizes, paths = _sizes_and_paths(args, bench_mesh.PATHS)
    if args.max_edge < 0 or (args.scene and args.max_edge):
        raise UsageError("--max-edge M >= 0 splits a procedural house's triangles, not a "
                         "--scene's")
    width, height = parse_resolution(args.resolution)
    try:
        house, mesh = bench_mesh.load_scene(args.scene, args.semantics, args.split, args.seed,
                                            args.max_edge)
    except ValueError as e:
        raise UsageError(str(e)) from None
    rows = bench_mesh.bench_mesh(mesh, house, sizes, Camera(width=width, height=height),
                                 args.repeats, paths)
    print(bench_mesh.format_table(rows))


# Bound of the on-disk compile cache (oldest entries go first). A bound also makes JAX lock the
# directory around reads and writes, so processes side by side can share it.
COMPILE_CACHE_BYTES = 4 * 2 ** 30


def compile_cache_dir() -> str:
    """Where ``ofjax`` keeps compiled programs between runs: $JAX_COMPILATION_CACHE_DIR if set,
    else $XDG_CACHE_HOME/ofjax/xla (~/.cache/ofjax/xla). A second run, a sweep's later points
    and a resumed run then skip compiling the episode loop (a minute or more at scale); results
    do not depend on it (the cache is keyed by the program, its options and the versions)."""
    explicit = os.environ.get("JAX_COMPILATION_CACHE_DIR")
    if explicit:
        return explicit
    root = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(root, "ofjax", "xla")


# What mujoco.mjx prints (to stdout, with print) on import when the optional Warp backend is
# not installed; ofjax never uses Warp.
WARP_NOTICES = ("Failed to import warp:", "Failed to import mujoco_warp:")


def import_mjx_quietly() -> None:
    """Imports mujoco.mjx (first, before anything else does) without its Warp notices; any
    other output of the import passes through."""
    with contextlib.redirect_stdout(io.StringIO()) as captured:
        from mujoco import mjx  # noqa: F401
    sys.stdout.write("".join(line for line in captured.getvalue().splitlines(keepends=True)
                             if not line.startswith(WARP_NOTICES)))


# XLA's GPU autotuner times candidate kernels on the device while it compiles. ofjax's programs
# are gathers, scatters, reductions and elementwise fusions with few matmuls, and a run compiles
# its episode loop while the episodes' own programs run on the device: there the autotuner's
# timings wait behind them. Without it the 2,000-episode run's loop compiled in 18.2 s instead
# of 33.9 s, the cold run took 66.7 s instead of 71.8 s, and the loop 7.7 s against 7.5 s, with
# identical rows (one H100, one run each; BENCHMARKS.md).
NO_AUTOTUNE = "--xla_gpu_autotune_level=0"


def without_autotuning() -> None:
    """Adds NO_AUTOTUNE to XLA_FLAGS (read when JAX's backend starts) unless the user's
    XLA_FLAGS already choose an autotune level."""
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_gpu_autotune_level" not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} {NO_AUTOTUNE}".strip()


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser().parse_args(argv)  # --help and bad flags end here, before JAX loads
    args.argv = argv
    # Leave GPU memory to other processes (a VLM server beside the run, say); JAX reads this
    # when its backend starts, which is after this point.
    os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
    without_autotuning()
    import jax
    jax.config.update("jax_compilation_cache_dir", compile_cache_dir())
    jax.config.update("jax_compilation_cache_max_size", COMPILE_CACHE_BYTES)
    # every program, not only those that took a second to compile: a run's dozens of small
    # ones (episode generation, reset, hand-over) otherwise compile again in every process
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    import_mjx_quietly()
    handlers = {"run": _cmd_run, "sweep": _cmd_sweep, "world": _cmd_world, "bench": _cmd_bench,
                "pointnav": pointnav_cli.handle, "frontiernet": frontiernet_cli.handle,
                "report": paper_report.handle, "prompts": prompt_study.handle}
    try:
        handlers[args.command](args)
    except UsageError as e:
        print(f"ofjax: error: {e}", file=sys.stderr)
        return 2
    except CommandFailed as e:
        print(f"ofjax: error: {e}", file=sys.stderr)
        return 1
    except OSError as e:  # a folder that cannot be written, a disk that is full: named, no trace
        print(f"ofjax: error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("ofjax: interrupted", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
