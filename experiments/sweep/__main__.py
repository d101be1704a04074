from experiments.sweep.cli import main

raise SystemExit(main())
