from activemocap.cli import main

raise SystemExit(main())
