"""The command lines (tvc-estimate, tvc-diagnose, tvc-import, tvc-emps, tvc-model-report,
tvc-demo): argument parsing and printing only, around library functions that return data."""
