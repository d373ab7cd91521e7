"""dtpipe's built-in stages, one module each; `dtpipe.registry.BUILTIN` lists them.

Each module follows the contract in `dtpipe.stage`: VERSION, TAKES, GIVES, a frozen Config and a
pure run(inputs, config). Heavy libraries are imported inside run(), so listing stages is cheap.
"""
