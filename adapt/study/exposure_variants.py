"""The learning curve's variant names (adapt/study/exposure.py), apart so the CLI lists them without
importing torch. "job" is not a module but the product's job on the buffer (adapt/study/exposure_job.py)."""

VARIANTS = ("set", "set-l2", "set-x", "set-x-l2", "x-adabn", "x-bn", "x-adapter-fpn", "x-ft", "x-adabn+set", "x-bn+set",
            "bn", "bn+set", "adapter-fpn", "adapter-fpn+set", "job")
