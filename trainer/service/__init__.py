"""The training service: HTTP app (``app``), process (``server``), job runner (``runner``), job
parameters (``params``) and job types (``job_types``); docs/service.md."""
