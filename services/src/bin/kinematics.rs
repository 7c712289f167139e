fn main() {
    haptics_services::service_main(haptics_services::kinematics::SERVICE, haptics_services::kinematics::run)
}
