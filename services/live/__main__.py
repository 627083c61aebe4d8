from services.live.server import main

raise SystemExit(main())
