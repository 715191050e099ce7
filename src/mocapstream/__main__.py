from mocapstream.cli import main

raise SystemExit(main())
