"""The stages of ``harness run``, one module each, computing only (no files, no run directory).

plant -> impulse -> identify -> control -> closed_loop. Each stage is a function from
typed inputs (upstream results, its config section, an explicit Generator) to a frozen
result dataclass that carries everything the later stages and the report need. Writing
artifacts (``harness.io.artifacts``), figures and the report (``harness.report``) are
separate steps that take these results; ``harness.run`` goes through them in order.
"""
