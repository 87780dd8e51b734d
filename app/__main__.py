from facerecon.cli import main

raise SystemExit(main())
