from ma2t_pl.cli import main

main()
