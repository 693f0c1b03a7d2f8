"""Rerun recording of a needle-steering run (issue 4).

The module turns a run result (a mapping of equal-length 1-D columns, one entry per
control step; see :data:`REQUIRED_COLUMNS`) into a Rerun recording, following the
patterns of Rerun's own example scripts: the same ``--headless --connect --serve --save``
flags, a hierarchy of entity paths, static data logged once, a blueprint declared in code.

Like every model and controller in needlesim it returns data and warnings and never
prints or exits; the CLI prints the warnings.

Typical use by the CLI::

    parser = argparse.ArgumentParser()
    recording.add_sink_args(parser)      # --headless --connect --serve --url --save --stdout
    args = parser.parse_args()
    rec = recording.Recorder.from_args(args, out_dir)   # writes out_dir/run.rrd
    for w in rec.warnings: print(w)       # e.g. "rerun: no viewer at ...; writing ... only"
    rec.log_scene(scene.model, scene.data)              # optional, static
    # live, in chunks (sim.simulate calls on_rows(start, stop, columns_slice)):
    result = sim.simulate(batch, on_rows=lambda a, b, cols: rec.log_chunk(cols))
    rec.log_events(result.events[0])      # (step, l, text) events once they are known
    # ... or all at once:  rec.log_result(result.run_columns(0), events=result.events[0])
    for w in rec.close(): print(w)
    # --serve: the served viewer runs in a process of its own and outlives this one

Flags (from ``rr.script_add_args``): no flag spawns a viewer beside the file (when a
display exists, else a warning); ``--headless`` only the file; ``--connect [--url U]``
streams to a running viewer (default ``rerun+http://127.0.0.1:9876/proxy``) and writes
the file; ``--serve`` starts ``rerun --serve-web`` in a process of its own, listening on
``--bind`` (127.0.0.1 unless asked otherwise; gRPC on ``--url``'s port or 9876, the web
viewer on ``--web-port``, 9090), logs to it and writes the file; the served viewer
stays up after the run until the user stops it (the note gives its pid);
``--save PATH`` writes PATH instead of ``out_dir/run.rrd`` and nothing else.

Timelines
---------
``step`` (sequence): the control step. ``l`` (duration): the insertion length. Rerun
has no "length" index type, so ``l`` is logged as a duration with 1 s standing for 1 m:
the viewer shows 25 mm of insertion as ``25ms``. The nanosecond resolution of Rerun's
durations is 1 nm of insertion, far below anything the model resolves.

Entity paths (all below an optional ``prefix``, used to overlay several runs)
----------------------------------------------------------------------------------
``/``                                     static ViewCoordinates RIGHT_HAND_Z_DOWN (z = depth)
``world/tissue/<geom>``                   tissue layers from the MJCF model, translucent
``world/obstacles/<geom>``                obstacles (vessels, bones, organs)
``world/target`` or ``world/target/<geom>`` the target
``world/target/tolerance``                a translucent ball of the target's tolerance (m)
``world/other/<geom>``                    geoms the classifier does not recognise
``world/needle/tip``                      Transform3D per step (+ static axes)
``world/needle/path``                     the inserted path: one 2-point segment per step
``world/needle/path_estimate``            the observer's path (x_hat, y, z): a Points3D bead
                                          at the first row of every 2 mm of insertion
``world/planned/<name>``                  planned paths (:meth:`Recorder.log_planned_path`)
``plots/states/{x,beta,gamma}/{true,estimate}``  Scalars: x in mm (as the figures), angles rad
``plots/curvature/{true,estimate}``       kappa and kappa_hat
``plots/control/u``                       spin input u (rad/m)
``plots/clearance/min``                   min_clearance in mm, steps with nan skipped
``plots/layer``                           tissue layer index (when given)
``cameras/<camera>/image``, ``cameras/<camera>/image/tip``   imaging frames + detected tip
``events``                                TextLog

The path segments are logged per step (cost O(N), batched like the scalars) and the 3D
view of the blueprint shows every segment from the start of the run to the time cursor,
so scrubbing the time line grows the path. Opened without the blueprint, a viewer shows
the latest segment only.

The observer is reduced (model.md section 2): it estimates only x, beta and gamma.
The estimated path is therefore (x_hat, y, z): the true y and z with the estimated x.
"""

from .blueprint import make_blueprint
from .recorder import Recorder
from .scene import (
    GEOM_CATEGORY_GROUPS,
    GEOM_CATEGORY_PREFIXES,
    classify_geom,
    scene_archetypes,
)
from .sinks import (
    APPLICATION_ID,
    DEFAULT_GRPC_URL,
    RRD_NAME,
    add_sink_args,
    close_stream,
    grpc_reachable,
    open_stream,
)
from .style import OPTIONAL_COLUMNS, REQUIRED_COLUMNS

__all__ = [
    "APPLICATION_ID",
    "DEFAULT_GRPC_URL",
    "GEOM_CATEGORY_GROUPS",
    "GEOM_CATEGORY_PREFIXES",
    "OPTIONAL_COLUMNS",
    "REQUIRED_COLUMNS",
    "RRD_NAME",
    "Recorder",
    "add_sink_args",
    "classify_geom",
    "close_stream",
    "grpc_reachable",
    "make_blueprint",
    "open_stream",
    "scene_archetypes",
]
