from resworld_cli import main

raise SystemExit(main())
