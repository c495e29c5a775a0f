from gasmap.cli import main

main()
