from ma2t_pl.cli import console_main

raise SystemExit(console_main())
