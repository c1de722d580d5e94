from robcal.cli import main

raise SystemExit(main())
