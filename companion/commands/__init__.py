"""Subcommands of ``companion`` (one module each: ``register(subparsers)``, ``run(args)``)."""
