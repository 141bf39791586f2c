from groundviz.cli import main

main()
