from aero_jax.identify.cli import main

raise SystemExit(main())
