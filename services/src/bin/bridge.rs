fn main() {
    haptics_services::service_main_exiting_at_once(haptics_services::bridge::SERVICE, haptics_services::bridge::run)
}
