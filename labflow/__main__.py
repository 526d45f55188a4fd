from labflow.cli import main

raise SystemExit(main())
