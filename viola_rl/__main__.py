from viola_rl.cli import main

raise SystemExit(main())
