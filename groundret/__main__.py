from groundret.cli import main

main()
