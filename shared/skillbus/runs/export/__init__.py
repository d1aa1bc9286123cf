"""`skillbus export RUN`: a finished run's learned skill, written for a real UR.

    skillbus export runs/x --format urscript  --out skill.script       # servoj stream, 125 Hz (CB3)
    skillbus export runs/x --format ur-rtde   --out skill.py --rate 500  # ur_rtde script, e-Series
    skillbus export runs/x --format csv       --out skill.csv
    skillbus export runs/x --format ros2-yaml --out skill.yaml         # JointTrajectory for ros2_control
    skillbus export runs/x --format ros2      --out skill_bag          # the same, as a rosbag2 (MCAP)

Modules: ``options`` (the formats, :class:`~skillbus.runs.export.options.ExportOptions`,
``ExportError``), ``skill`` (the run's policy at the export rate: what is exported),
``limits`` (the joint limit checks), the renderers ``render_urscript``,
``render_ur_rtde`` (filling in the program ``ur_rtde_program``), ``render_csv`` and
``render_ros2`` (ros2-yaml and the ros2 bag), ``text`` (what the text formats share), and
``command`` (:func:`~skillbus.runs.export.command.export_run`, the command). Their public
names are the faces of :mod:`skillbus.runs`.

What is checked, before anything is written
-------------------------------------------
- the run finished (run.json ``status``), its task.toml matches the run's digest, and
  the exported policy did not end in a protective stop in the simulation;
- every sample within the UR5's joint position limits (the URDF's);
- joint speed <= pi rad/s and acceleration <= 40 rad/s^2 (the UR profiles' limits,
  ur_rtde's), by finite differences of the written positions at the export rate, with
  the arm at rest before the first sample and after the last: the stream starts from
  standstill at the first pose (after the move there) and the arm stops at the last.
The values checked are the written ones (positions rounded to 1e-8 rad). A refusal
names the joint, the time, the value and the limit (``ExportError``). Files are
written through a temporary file and an atomic rename, so a reader (or a robot) never
sees half a program. No output carries a time stamp: the same run and options give the
same bytes.
"""
