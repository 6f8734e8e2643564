from ignota.cli import main

raise SystemExit(main())
