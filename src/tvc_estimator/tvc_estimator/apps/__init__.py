"""The command lines (tvc-estimate, tvc-model-report, tvc-demo in :mod:`.cli`; tvc-diagnose in
:mod:`.diagnose`; tvc-import, tvc-emps in :mod:`.importing`): each parses its arguments, calls
library functions that return data, and prints and writes what they return. The functions
that exist only for one tool live beside its command line: the main job's stages
(:mod:`.demo`), the diagnosis entry points (:func:`.diagnose.diagnose_pendulum`,
:func:`.diagnose.diagnose_rigid`), the EMPS benchmark (:func:`.importing.emps_benchmark`)."""
