from arthromap.cli import main

raise SystemExit(main())
