fn main() {
    haptics_services::service_main(haptics_services::display::SERVICE, haptics_services::display::run)
}
