"""Closed-loop evaluation: running episodes (one process, Ray, or simulator processes around one batched model),
the plan of settings x tasks x trials, and the store a killed run resumes from. Reporting on them: `reporting`."""
